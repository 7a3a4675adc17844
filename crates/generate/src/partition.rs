//! Partitions: cutting one global mesh into clusters like a solver's ranks.
//!
//! - [`Partition::Graph`]: greedy graph growing (Farhat's algorithm) on the element dual graph:
//!   parts are grown one after another by breadth-first search from a seed on the frontier of the
//!   parts already grown, each until it holds its share of the remaining weight. Parts come out
//!   connected in the graph sense (except the last, which takes what is left), non-convex, and
//!   balanced to within one node's weight.
//! - [`Partition::Sfc`]: element centroids sorted along a Morton curve, cut into equal chunks.
//! - [`Partition::Interleaved`]: helical slabs about the longest axis of the bounding box,
//!   `cluster = floor(K·θ/2π + ρ/w + a/w) mod K`, so a ray re-enters every cluster many times.

use crate::{GenerateError, Partition};
use rayon::prelude::*;
use shellmarch_mesh::{Association, Cluster, ElemType, Elements, Field, GlobalIdSource, Mesh};
use std::collections::VecDeque;

/// One mesh with global vertex indices, before it is cut into clusters.
pub(crate) struct Global {
    pub positions: Vec<[f64; 3]>,
    /// Global id of every vertex.
    pub ids: Vec<u64>,
    pub id_source: GlobalIdSource,
    /// Elements, indices into `positions`.
    pub elements: Elements,
    pub point_fields: Vec<Field>,
    /// Cell fields in element order (tets, pyramids, wedges, hexes).
    pub cell_fields: Vec<Field>,
}

pub(crate) fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Repartitions any mesh into `clusters` clusters. Vertices are identified across the input
/// clusters by their global ids; point fields and cell fields present in every input cluster
/// (same name, association and component count) are carried over, others are dropped.
pub fn partition(
    mesh: &Mesh,
    clusters: usize,
    how: Partition,
    seed: u64,
) -> Result<Mesh, GenerateError> {
    let g = flatten(mesh)?;
    let part = assign(&g, clusters, how, seed)?;
    build_clusters(&g, &part, clusters)
}

/// Merges the clusters of a mesh into one [`Global`] by global vertex id.
pub(crate) fn flatten(mesh: &Mesh) -> Result<Global, GenerateError> {
    if mesh.elements() == 0 {
        return Err(GenerateError::EmptyMesh);
    }
    let mut ids: Vec<u64> = mesh
        .clusters
        .iter()
        .flat_map(|c| c.global_ids.iter().copied())
        .collect();
    ids.par_sort_unstable();
    ids.dedup();
    let local_to_global: Vec<Vec<u32>> = mesh
        .clusters
        .par_iter()
        .map(|c| {
            c.global_ids
                .iter()
                .map(|id| ids.binary_search(id).unwrap() as u32)
                .collect()
        })
        .collect();
    let nv = ids.len();
    let mut positions = vec![[f64::NAN; 3]; nv];
    for (c, l2g) in mesh.clusters.iter().zip(&local_to_global) {
        for (p, &g) in c.positions.iter().zip(l2g) {
            positions[g as usize] = *p;
        }
    }
    let id_source = mesh
        .clusters
        .first()
        .map(|c| c.global_id_source)
        .unwrap_or(GlobalIdSource::File);
    // Fields common to all clusters.
    let common = |assoc: Association| -> Vec<(String, usize)> {
        let first = &mesh.clusters[0];
        first
            .fields
            .iter()
            .filter(|f| f.association == assoc)
            .filter(|f| {
                mesh.clusters.iter().all(|c| {
                    c.field(&f.name)
                        .is_some_and(|g| g.association == assoc && g.components == f.components)
                })
            })
            .map(|f| (f.name.clone(), f.components))
            .collect()
    };
    let mut point_fields = Vec::new();
    for (name, nc) in common(Association::Point) {
        let mut values = vec![0.0; nv * nc];
        for (c, l2g) in mesh.clusters.iter().zip(&local_to_global) {
            let f = c.field(&name).unwrap();
            for (l, &g) in l2g.iter().enumerate() {
                values[g as usize * nc..(g as usize + 1) * nc]
                    .copy_from_slice(&f.values[l * nc..(l + 1) * nc]);
            }
        }
        point_fields.push(Field {
            name,
            association: Association::Point,
            components: nc,
            values,
        });
    }
    let mut elements = Elements::default();
    for (c, l2g) in mesh.clusters.iter().zip(&local_to_global) {
        let m = |v: &[u32]| -> Vec<u32> { v.iter().map(|&i| l2g[i as usize]).collect() };
        for t in ElemType::ALL {
            for i in 0..c.elements.count(t) {
                elements.push(t, &m(c.elements.vertices(t, i)));
            }
        }
    }
    let mut cell_fields = Vec::new();
    for (name, nc) in common(Association::Cell) {
        let mut values = Vec::with_capacity(mesh.elements() * nc);
        for t in ElemType::ALL {
            for c in &mesh.clusters {
                let f = c.field(&name).unwrap();
                let off = c.elements.type_offset(t);
                let n = c.elements.count(t);
                values.extend_from_slice(&f.values[off * nc..(off + n) * nc]);
            }
        }
        cell_fields.push(Field {
            name,
            association: Association::Cell,
            components: nc,
            values,
        });
    }
    Ok(Global {
        positions,
        ids,
        id_source,
        elements,
        point_fields,
        cell_fields,
    })
}

fn check_clusters(clusters: usize, elements: usize) -> Result<(), GenerateError> {
    if clusters == 0 || clusters > elements || clusters > u32::MAX as usize {
        return Err(GenerateError::BadClusterCount { clusters, elements });
    }
    Ok(())
}

/// A cluster number per element (element order) by the chosen method.
pub(crate) fn assign(
    g: &Global,
    k: usize,
    how: Partition,
    seed: u64,
) -> Result<Vec<u32>, GenerateError> {
    let n = g.elements.total();
    check_clusters(k, n)?;
    Ok(match how {
        Partition::Sfc => sfc(&centroids(g), k),
        Partition::Interleaved => interleaved(&centroids(g), k, seed),
        Partition::Graph => {
            let (xadj, adj) = dual_graph(g);
            grow(
                n,
                k,
                seed,
                |_| 1,
                |e, out| {
                    out.extend(
                        adj[xadj[e] as usize..xadj[e + 1] as usize]
                            .iter()
                            .map(|&x| x as usize),
                    )
                },
            )
        }
    })
}

/// Element centroids in element order.
pub(crate) fn centroids(g: &Global) -> Vec<[f64; 3]> {
    let p = &g.positions;
    fn avg<const N: usize>(p: &[[f64; 3]], e: &[[u32; N]]) -> Vec<[f64; 3]> {
        e.par_iter()
            .map(|v| {
                let mut c = [0.0; 3];
                for &i in v {
                    for k in 0..3 {
                        c[k] += p[i as usize][k];
                    }
                }
                c.map(|x| x / N as f64)
            })
            .collect()
    }
    let mut c = avg(p, &g.elements.tets);
    c.extend(avg(p, &g.elements.pyramids));
    c.extend(avg(p, &g.elements.wedges));
    c.extend(avg(p, &g.elements.hexes));
    c
}

fn bounds(c: &[[f64; 3]]) -> [f64; 6] {
    shellmarch_mesh::bounds_of(c).unwrap_or([0.0, 0.0, 0.0, 1.0, 1.0, 1.0])
}

fn morton3(x: u32, y: u32, z: u32) -> u64 {
    fn spread(v: u32) -> u64 {
        let mut x = v as u64 & 0x1f_ffff;
        x = (x | x << 32) & 0x1f00000000ffff;
        x = (x | x << 16) & 0x1f0000ff0000ff;
        x = (x | x << 8) & 0x100f00f00f00f00f;
        x = (x | x << 4) & 0x10c30c30c30c30c3;
        x = (x | x << 2) & 0x1249249249249249;
        x
    }
    spread(x) | spread(y) << 1 | spread(z) << 2
}

/// Morton order of the centroids cut into `k` chunks of equal element count.
pub(crate) fn sfc(c: &[[f64; 3]], k: usize) -> Vec<u32> {
    let b = bounds(c);
    let ext = (0..3)
        .map(|i| b[i + 3] - b[i])
        .fold(0.0f64, f64::max)
        .max(1e-300);
    let scale = ((1u64 << 21) - 1) as f64 / ext;
    let mut keys: Vec<(u64, u32)> = c
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            let q = |a: usize| (((p[a] - b[a]) * scale).clamp(0.0, 2097151.0)) as u32;
            (morton3(q(0), q(1), q(2)), i as u32)
        })
        .collect();
    keys.par_sort_unstable();
    let n = c.len();
    let mut part = vec![0u32; n];
    for (rank, &(_, i)) in keys.iter().enumerate() {
        part[i as usize] = (rank * k / n) as u32;
    }
    part
}

/// Helical slabs about the longest bounding-box axis: about 6 slabs per cluster across the
/// diagonal, so every cluster is re-entered several times along a ray.
pub(crate) fn interleaved(c: &[[f64; 3]], k: usize, seed: u64) -> Vec<u32> {
    let b = bounds(c);
    let ext: Vec<f64> = (0..3).map(|i| b[i + 3] - b[i]).collect();
    let ax = (0..3).max_by(|&i, &j| ext[i].total_cmp(&ext[j])).unwrap();
    let (u, v) = ((ax + 1) % 3, (ax + 2) % 3);
    let mid = [
        0.5 * (b[0] + b[3]),
        0.5 * (b[1] + b[4]),
        0.5 * (b[2] + b[5]),
    ];
    let diag = ext.iter().map(|e| e * e).sum::<f64>().sqrt().max(1e-300);
    let w = diag / (6.0 * k as f64);
    let phase = (splitmix64(seed) % k as u64) as i64;
    let kk = k as f64;
    c.par_iter()
        .map(|p| {
            let (du, dv, da) = (p[u] - mid[u], p[v] - mid[v], p[ax] - mid[ax]);
            let theta = dv.atan2(du);
            let rho = (du * du + dv * dv).sqrt();
            let s = kk * theta / std::f64::consts::TAU + rho / w + da / w;
            (s.floor() as i64 + phase).rem_euclid(k as i64) as u32
        })
        .collect()
}

/// The element dual graph (shared faces) in CSR form.
fn dual_graph(g: &Global) -> (Vec<u64>, Vec<u32>) {
    let n = g.elements.total();
    let mut faces: Vec<([u32; 4], u32)> = Vec::new();
    for (e, (t, _, v)) in g.elements.iter().enumerate() {
        let e = e as u32;
        for f in t.faces() {
            let mut key = [u32::MAX; 4];
            for (k, &i) in f.iter().enumerate() {
                key[k] = v[i as usize];
            }
            key[..f.len()].sort_unstable();
            faces.push((key, e));
        }
    }
    faces.par_sort_unstable();
    let mut deg = vec![0u64; n + 1];
    let mut edges: Vec<(u32, u32)> = Vec::new();
    let mut i = 0;
    while i < faces.len() {
        let mut j = i + 1;
        while j < faces.len() && faces[j].0 == faces[i].0 {
            j += 1;
        }
        for w in faces[i..j].windows(2) {
            edges.push((w[0].1, w[1].1));
            deg[w[0].1 as usize + 1] += 1;
            deg[w[1].1 as usize + 1] += 1;
        }
        i = j;
    }
    for i in 0..n {
        deg[i + 1] += deg[i];
    }
    let mut fill = deg.clone();
    let mut adj = vec![0u32; deg[n] as usize];
    for (a, b) in edges {
        adj[fill[a as usize] as usize] = b;
        fill[a as usize] += 1;
        adj[fill[b as usize] as usize] = a;
        fill[b as usize] += 1;
    }
    (deg, adj)
}

/// Greedy graph growing: parts grown one at a time by BFS, each to its share of the remaining
/// weight; the next seed is the oldest unassigned node left on the previous part's frontier.
pub(crate) fn grow(
    n: usize,
    k: usize,
    seed: u64,
    weight: impl Fn(usize) -> u64,
    neighbours: impl Fn(usize, &mut Vec<usize>),
) -> Vec<u32> {
    const NONE: u32 = u32::MAX;
    let total: u64 = (0..n).map(&weight).sum();
    let mut part = vec![NONE; n];
    let mut done = 0u64;
    let mut queue: VecDeque<usize> = VecDeque::new();
    let mut frontier: VecDeque<usize> = VecDeque::from([(splitmix64(seed) % n as u64) as usize]);
    let mut scan = 0usize;
    let mut nb = Vec::new();
    for p in 0..k {
        let target = (total - done + (k - p) as u64 / 2) / (k - p) as u64;
        let last = p + 1 == k;
        let mut w = 0u64;
        queue.clear();
        while last || w < target {
            let c = match queue.pop_front() {
                Some(c) => c,
                None => {
                    // A new seed: the previous frontier first, else the first unassigned node.
                    let mut s = None;
                    while let Some(c) = frontier.pop_front() {
                        if part[c] == NONE {
                            s = Some(c);
                            break;
                        }
                    }
                    if s.is_none() {
                        while scan < n && part[scan] != NONE {
                            scan += 1;
                        }
                        if scan < n {
                            s = Some(scan);
                        }
                    }
                    match s {
                        Some(c) => c,
                        None => break,
                    }
                }
            };
            if part[c] != NONE {
                continue;
            }
            part[c] = p as u32;
            w += weight(c);
            nb.clear();
            neighbours(c, &mut nb);
            for &x in &nb {
                if part[x] == NONE {
                    queue.push_back(x);
                }
            }
        }
        done += w;
        frontier = std::mem::take(&mut queue);
    }
    part
}

/// Cuts a global mesh into clusters by a cluster number per element (element order). Each
/// cluster gets its own vertex array in first-use order, global ids, and the fields.
pub(crate) fn build_clusters(g: &Global, part: &[u32], k: usize) -> Result<Mesh, GenerateError> {
    let n = g.elements.total();
    check_clusters(k, n)?;
    assert_eq!(part.len(), n);
    // Per type: element indices bucketed by cluster (stable).
    let mut order: Vec<(Vec<u32>, Vec<usize>)> = Vec::new();
    for t in ElemType::ALL {
        let off = g.elements.type_offset(t);
        let cnt = g.elements.count(t);
        let mut start = vec![0usize; k + 1];
        for &c in &part[off..off + cnt] {
            start[c as usize + 1] += 1;
        }
        for c in 0..k {
            if start[c + 1] > ElemType::MAX_PER_TYPE {
                return Err(GenerateError::TooLarge {
                    elements: n,
                    why: "more than 2^30-1 elements of one type in one cluster",
                });
            }
            start[c + 1] += start[c];
        }
        let mut pos = start.clone();
        let mut o = vec![0u32; cnt];
        for (i, &c) in part[off..off + cnt].iter().enumerate() {
            o[pos[c as usize]] = i as u32;
            pos[c as usize] += 1;
        }
        order.push((o, start));
    }
    let nv = g.positions.len();
    let clusters: Vec<Cluster> = (0..k)
        .into_par_iter()
        .map_init(
            || vec![u32::MAX; nv],
            |scratch, c| {
                let mut l2g: Vec<u32> = Vec::new();
                let mut map = |v: u32| -> u32 {
                    let s = &mut scratch[v as usize];
                    if *s == u32::MAX {
                        *s = l2g.len() as u32;
                        l2g.push(v);
                    }
                    *s
                };
                let range = |t: usize| {
                    let (o, s) = &order[t];
                    &o[s[c]..s[c + 1]]
                };
                fn remap<const N: usize>(
                    src: &[[u32; N]],
                    idx: &[u32],
                    map: &mut impl FnMut(u32) -> u32,
                ) -> Vec<[u32; N]> {
                    idx.iter()
                        .map(|&i| src[i as usize].map(&mut *map))
                        .collect()
                }
                let elements = Elements {
                    tets: remap(&g.elements.tets, range(0), &mut map),
                    pyramids: remap(&g.elements.pyramids, range(1), &mut map),
                    wedges: remap(&g.elements.wedges, range(2), &mut map),
                    hexes: remap(&g.elements.hexes, range(3), &mut map),
                };
                for &v in &l2g {
                    scratch[v as usize] = u32::MAX;
                }
                let mut fields: Vec<Field> = g
                    .point_fields
                    .iter()
                    .map(|f| {
                        let nc = f.components;
                        let mut values = Vec::with_capacity(l2g.len() * nc);
                        for &v in &l2g {
                            values.extend_from_slice(
                                &f.values[v as usize * nc..(v as usize + 1) * nc],
                            );
                        }
                        Field {
                            name: f.name.clone(),
                            association: f.association,
                            components: nc,
                            values,
                        }
                    })
                    .collect();
                for f in &g.cell_fields {
                    let nc = f.components;
                    let mut values = Vec::new();
                    for (ti, t) in ElemType::ALL.into_iter().enumerate() {
                        let off = g.elements.type_offset(t);
                        for &i in range(ti) {
                            let e = off + i as usize;
                            values.extend_from_slice(&f.values[e * nc..(e + 1) * nc]);
                        }
                    }
                    fields.push(Field {
                        name: f.name.clone(),
                        association: f.association,
                        components: nc,
                        values,
                    });
                }
                Cluster {
                    id: c as u32,
                    positions: l2g.iter().map(|&v| g.positions[v as usize]).collect(),
                    global_ids: l2g.iter().map(|&v| g.ids[v as usize]).collect(),
                    global_id_source: g.id_source,
                    elements,
                    fields,
                }
            },
        )
        .collect();
    Ok(Mesh { clusters })
}
