//! A solver's mesh part (borrowed arrays) checked and turned into a shellmarch cluster.

use crate::Error;
use shellmarch_mesh::{Cluster, ElemType, GlobalIdSource};

/// Vertex positions, `x, y, z` per vertex (flat: `3 × vertices` values).
#[derive(Clone, Copy, Debug)]
pub enum Positions<'a> {
    F64(&'a [f64]),
    F32(&'a [f32]),
}

impl Positions<'_> {
    fn len(&self) -> usize {
        match self {
            Positions::F64(p) => p.len(),
            Positions::F32(p) => p.len(),
        }
    }

    /// Checked f64 positions of `part`: a whole number of triples, every coordinate finite.
    pub(crate) fn to_f64(self, part: usize) -> Result<Vec<[f64; 3]>, Error> {
        let n = self.len();
        if n % 3 != 0 {
            return Err(Error::Length {
                part,
                array: "positions",
                got: n,
                want: n / 3 * 3 + 3,
            });
        }
        let get = |k: usize| match self {
            Positions::F64(p) => p[k],
            Positions::F32(p) => p[k] as f64,
        };
        let mut out = Vec::with_capacity(n / 3);
        for v in 0..n / 3 {
            let p = [get(3 * v), get(3 * v + 1), get(3 * v + 2)];
            if !p.iter().all(|x| x.is_finite()) {
                return Err(Error::NotFinite {
                    part,
                    array: "positions",
                    what: "vertex",
                    index: v,
                });
            }
            out.push(p);
        }
        Ok(out)
    }
}

/// Element connectivity, vertex indices from 0 in VTK vertex order.
#[derive(Clone, Copy, Debug)]
pub enum Connectivity<'a> {
    /// Per element type, flat: 4 indices per tet, 5 per pyramid, 6 per wedge, 8 per hex.
    /// Cell fields come in this order (tets, then pyramids, wedges, hexes).
    ByType {
        tets: &'a [u32],
        pyramids: &'a [u32],
        wedges: &'a [u32],
        hexes: &'a [u32],
    },
    /// VTK style: `types[c]` (10 tet, 11 voxel, 12 hex, 13 wedge, 14 pyramid) and the vertices of
    /// cell `c` at `cells[offsets[c]..offsets[c + 1]]` (`offsets` has one entry per cell plus
    /// one and starts at 0). Cell fields come in cell order.
    Vtk {
        cells: &'a [i64],
        offsets: &'a [i64],
        types: &'a [u8],
    },
}

/// One part (cluster) of this rank's mesh, borrowed from the solver.
#[derive(Clone, Copy, Debug)]
pub struct Part<'a> {
    /// Unique over all ranks; ties in depth order go to the smaller id.
    pub id: u32,
    pub positions: Positions<'a>,
    pub connectivity: Connectivity<'a>,
    /// Global vertex ids (seam vertices shared by parts carry the same id); `None`: derived
    /// from the exact bits of the positions.
    pub global_ids: Option<&'a [u64]>,
    /// Per cell (`Vtk`) or per element (`ByType`), non-zero: a ghost, not rendered.
    pub ghost: Option<&'a [u8]>,
}

impl<'a> Part<'a> {
    /// A part with positions and connectivity only.
    pub fn new(id: u32, positions: Positions<'a>, connectivity: Connectivity<'a>) -> Part<'a> {
        Part {
            id,
            positions,
            connectivity,
            global_ids: None,
            ghost: None,
        }
    }
}

/// Where each of the solver's cells went: `cell_to_element[c]` is its index in the cluster's
/// element order, `u32::MAX` for ghosts. `None` when cells map to elements one to one.
pub(crate) struct Converted {
    pub cluster: Cluster,
    pub cell_to_element: Option<Vec<u32>>,
    pub cells: usize,
    /// Hash of the connectivity the solver passed, so `set_positions` can tell it is unchanged.
    pub connectivity_hash: u64,
}

fn vtk_kind(t: u8) -> Option<(ElemType, usize, Option<[usize; 8]>)> {
    match t {
        10 => Some((ElemType::Tet, 4, None)),
        11 => Some((ElemType::Hex, 8, Some([0, 1, 3, 2, 4, 5, 7, 6]))),
        12 => Some((ElemType::Hex, 8, None)),
        13 => Some((ElemType::Wedge, 6, None)),
        14 => Some((ElemType::Pyramid, 5, None)),
        _ => None,
    }
}

/// FNV-1a over 64-bit words.
fn hash_words(h: &mut u64, words: impl Iterator<Item = u64>) {
    for w in words {
        *h ^= w;
        *h = h.wrapping_mul(0x100_0000_01b3);
    }
}

fn check_len(part: usize, array: &'static str, got: usize, want: usize) -> Result<(), Error> {
    if got != want {
        return Err(Error::Length {
            part,
            array,
            got,
            want,
        });
    }
    Ok(())
}

/// Checks every array of part `k` (lengths, index ranges, finite coordinates, cell types) and
/// builds its cluster.
pub(crate) fn convert(k: usize, p: &Part<'_>) -> Result<Converted, Error> {
    let positions = p.positions.to_f64(k)?;
    let nv = positions.len();
    let mut c = Cluster::new(p.id);
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    let idx = |array: &'static str, index: usize, v: i64| -> Result<u32, Error> {
        if v < 0 || v as u64 >= nv as u64 {
            return Err(Error::Index {
                part: k,
                array,
                index,
                value: v,
                limit: nv,
            });
        }
        Ok(v as u32)
    };
    let (cells, cell_to_element) = match p.connectivity {
        Connectivity::ByType {
            tets,
            pyramids,
            wedges,
            hexes,
        } => {
            let arrays: [(&'static str, &[u32], usize); 4] = [
                ("tets", tets, 4),
                ("pyramids", pyramids, 5),
                ("wedges", wedges, 6),
                ("hexes", hexes, 8),
            ];
            let mut total = 0;
            for (name, a, n) in arrays {
                if a.len() % n != 0 {
                    return Err(Error::Length {
                        part: k,
                        array: name,
                        got: a.len(),
                        want: a.len() / n * n + n,
                    });
                }
                for (j, &v) in a.iter().enumerate() {
                    idx(name, j / n, v as i64)?;
                }
                hash_words(&mut h, a.iter().map(|&v| v as u64));
                hash_words(&mut h, std::iter::once(u64::MAX));
                total += a.len() / n;
            }
            if let Some(g) = p.ghost {
                check_len(k, "ghost", g.len(), total)?;
            }
            let keep = |e: usize| p.ghost.is_none_or(|g| g[e] == 0);
            let mut e = 0usize;
            let mut map = p.ghost.map(|_| Vec::with_capacity(total));
            let mut kept = 0u32;
            let mut push_map = |e: usize, map: &mut Option<Vec<u32>>| {
                if let Some(m) = map {
                    if keep(e) {
                        m.push(kept);
                        kept += 1;
                    } else {
                        m.push(u32::MAX);
                    }
                }
            };
            for v in tets.chunks_exact(4) {
                if keep(e) {
                    c.elements.tets.push(v.try_into().expect("4"));
                }
                push_map(e, &mut map);
                e += 1;
            }
            for v in pyramids.chunks_exact(5) {
                if keep(e) {
                    c.elements.pyramids.push(v.try_into().expect("5"));
                }
                push_map(e, &mut map);
                e += 1;
            }
            for v in wedges.chunks_exact(6) {
                if keep(e) {
                    c.elements.wedges.push(v.try_into().expect("6"));
                }
                push_map(e, &mut map);
                e += 1;
            }
            for v in hexes.chunks_exact(8) {
                if keep(e) {
                    c.elements.hexes.push(v.try_into().expect("8"));
                }
                push_map(e, &mut map);
                e += 1;
            }
            (total, map)
        }
        Connectivity::Vtk {
            cells,
            offsets,
            types,
        } => {
            let n = types.len();
            check_len(k, "offsets", offsets.len(), n + 1)?;
            if let Some(g) = p.ghost {
                check_len(k, "ghost", g.len(), n)?;
            }
            if offsets[0] != 0 {
                return Err(Error::Offsets {
                    part: k,
                    cell: 0,
                    problem: format!("offsets[0] is {}, not 0", offsets[0]),
                });
            }
            if offsets[n] as u64 != cells.len() as u64 {
                return Err(Error::Offsets {
                    part: k,
                    cell: n,
                    problem: format!(
                        "offsets[{n}] is {} but `cells` has {} entries",
                        offsets[n],
                        cells.len()
                    ),
                });
            }
            // Per type, the cells in order; then element index = type base + rank in type.
            let mut kind = Vec::with_capacity(n);
            let mut counts = [0usize; 4];
            for cell in 0..n {
                let Some((t, nvert, perm)) = vtk_kind(types[cell]) else {
                    return Err(Error::CellType {
                        part: k,
                        cell,
                        vtk_type: types[cell],
                    });
                };
                let (a, b) = (offsets[cell], offsets[cell + 1]);
                if b < a || b - a != nvert as i64 {
                    return Err(Error::Offsets {
                        part: k,
                        cell,
                        problem: format!(
                            "cell of type {} has {} vertices (offsets {a}..{b}), expected {nvert}",
                            types[cell],
                            b - a
                        ),
                    });
                }
                let mut v = [0u32; 8];
                for j in 0..nvert {
                    let src = perm.map_or(j, |p| p[j]);
                    v[j] = idx("cells", cell, cells[a as usize + src])?;
                }
                let ghost = p.ghost.is_some_and(|g| g[cell] != 0);
                if !ghost {
                    match t {
                        ElemType::Tet => c.elements.tets.push(v[..4].try_into().expect("4")),
                        ElemType::Pyramid => {
                            c.elements.pyramids.push(v[..5].try_into().expect("5"))
                        }
                        ElemType::Wedge => c.elements.wedges.push(v[..6].try_into().expect("6")),
                        ElemType::Hex => c.elements.hexes.push(v),
                    }
                    kind.push((t as u8, counts[t as usize] as u32));
                    counts[t as usize] += 1;
                } else {
                    kind.push((u8::MAX, 0));
                }
            }
            hash_words(&mut h, cells.iter().map(|&v| v as u64));
            hash_words(&mut h, offsets.iter().map(|&v| v as u64));
            hash_words(&mut h, types.iter().map(|&v| v as u64));
            let mut base = [0u32; 4];
            for t in 1..4 {
                base[t] = base[t - 1] + counts[t - 1] as u32;
            }
            let map: Vec<u32> = kind
                .iter()
                .map(|&(t, r)| {
                    if t == u8::MAX {
                        u32::MAX
                    } else {
                        base[t as usize] + r
                    }
                })
                .collect();
            let identity = map.iter().enumerate().all(|(i, &m)| m as usize == i);
            (n, (!identity).then_some(map))
        }
    };
    if let Some(g) = p.ghost {
        hash_words(&mut h, g.iter().map(|&v| (v != 0) as u64));
    }
    c.positions = positions;
    match p.global_ids {
        Some(g) => {
            check_len(k, "global_ids", g.len(), nv)?;
            c.global_ids = g.to_vec();
            c.global_id_source = GlobalIdSource::File;
        }
        None => c.derive_global_ids_from_positions(),
    }
    Ok(Converted {
        cluster: c,
        cell_to_element,
        cells,
        connectivity_hash: h,
    })
}
