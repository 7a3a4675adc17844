//! From a decoded file piece (points, VTK cells, arrays) to shellmarch clusters: cell-type
//! filtering, ghost removal, optional split by a cell array, vertex compaction, global ids and
//! the permutation of cell fields into element order.

use crate::IngestError;
use shellmarch_mesh::{Association, Cluster, ElemType, Field, GlobalIdSource};
use std::collections::BTreeMap;
use std::path::Path;

/// One decoded array that becomes a field.
#[derive(Clone, Debug)]
pub(crate) struct RawArray {
    pub name: String,
    pub assoc: Association,
    pub components: usize,
    pub values: Vec<f64>,
}

/// One piece of a file as decoded, before it becomes clusters. `offsets` has one entry per cell
/// plus one and starts at 0; `conn` indices are already checked against the point count.
#[derive(Clone, Debug, Default)]
pub(crate) struct RawPiece {
    pub points: Vec<[f64; 3]>,
    pub offsets: Vec<usize>,
    pub conn: Vec<u32>,
    pub types: Vec<u32>,
    pub arrays: Vec<RawArray>,
    pub global_ids: Option<Vec<u64>>,
    pub ghost: Option<Vec<bool>>,
    pub split: Option<Vec<f64>>,
    /// Cluster id stored in the file by [`crate::write_vtu`].
    pub cluster_id: Option<u32>,
}

impl RawPiece {
    /// Appends another piece of the same file (a VTU may hold several `<Piece>`s).
    pub fn merge(&mut self, path: &Path, o: RawPiece) -> Result<(), IngestError> {
        if self.points.is_empty() && self.types.is_empty() {
            *self = o;
            return Ok(());
        }
        let base = u32::try_from(self.points.len()).map_err(|_| IngestError::TooLarge {
            path: path.into(),
            msg: "more than 2^32 points in one file".into(),
        })?;
        base.checked_add(o.points.len() as u32)
            .ok_or_else(|| IngestError::TooLarge {
                path: path.into(),
                msg: "more than 2^32 points in one file".into(),
            })?;
        let names = |p: &RawPiece| {
            p.arrays
                .iter()
                .map(|a| (a.name.clone(), a.assoc, a.components))
                .collect::<Vec<_>>()
        };
        if names(self) != names(&o)
            || self.global_ids.is_some() != o.global_ids.is_some()
            || self.ghost.is_some() != o.ghost.is_some()
            || self.split.is_some() != o.split.is_some()
        {
            return Err(IngestError::Malformed {
                path: path.into(),
                offset: 0,
                msg: "the <Piece>s of this file carry different arrays".into(),
            });
        }
        let cbase = self.conn.len();
        self.points.extend_from_slice(&o.points);
        self.conn.extend(o.conn.iter().map(|&v| v + base));
        self.offsets
            .extend(o.offsets.iter().skip(1).map(|&x| x + cbase));
        self.types.extend_from_slice(&o.types);
        for (a, b) in self.arrays.iter_mut().zip(o.arrays) {
            a.values.extend(b.values);
        }
        if let (Some(a), Some(b)) = (self.global_ids.as_mut(), o.global_ids) {
            a.extend(b);
        }
        if let (Some(a), Some(b)) = (self.ghost.as_mut(), o.ghost) {
            a.extend(b);
        }
        if let (Some(a), Some(b)) = (self.split.as_mut(), o.split) {
            a.extend(b);
        }
        Ok(())
    }
}

/// What a piece gave.
#[derive(Debug, Default)]
pub(crate) struct Assembled {
    pub clusters: Vec<Cluster>,
    pub skipped_cells: usize,
    pub skipped_by_kind: BTreeMap<String, usize>,
    pub ghost_cells_dropped: usize,
}

enum Kind {
    Volume(ElemType, Option<[usize; 8]>),
    Lower(&'static str),
    Unsupported(&'static str),
}

/// VTK_VOXEL to hexahedron vertex order.
const VOXEL_TO_HEX: [usize; 8] = [0, 1, 3, 2, 4, 5, 7, 6];

fn classify(t: u32) -> Kind {
    match t {
        10 => Kind::Volume(ElemType::Tet, None),
        11 => Kind::Volume(ElemType::Hex, Some(VOXEL_TO_HEX)),
        12 => Kind::Volume(ElemType::Hex, None),
        13 => Kind::Volume(ElemType::Wedge, None),
        14 => Kind::Volume(ElemType::Pyramid, None),
        0 => Kind::Lower("empty_cell"),
        1 => Kind::Lower("vertex"),
        2 => Kind::Lower("poly_vertex"),
        3 => Kind::Lower("line"),
        4 => Kind::Lower("poly_line"),
        5 => Kind::Lower("triangle"),
        6 => Kind::Lower("triangle_strip"),
        7 => Kind::Lower("polygon"),
        8 => Kind::Lower("pixel"),
        9 => Kind::Lower("quad"),
        _ => Kind::Unsupported(unsupported_name(t)),
    }
}

pub(crate) fn unsupported_name(t: u32) -> &'static str {
    match t {
        15 => "pentagonal_prism",
        16 => "hexagonal_prism",
        21 => "quadratic_edge",
        22 => "quadratic_triangle",
        23 => "quadratic_quad",
        24 => "quadratic_tetra",
        25 => "quadratic_hexahedron",
        26 => "quadratic_wedge",
        27 => "quadratic_pyramid",
        28 => "biquadratic_quad",
        29 => "triquadratic_hexahedron",
        30 => "quadratic_linear_quad",
        31 => "quadratic_linear_wedge",
        32 => "biquadratic_quadratic_wedge",
        33 => "biquadratic_quadratic_hexahedron",
        34 => "biquadratic_triangle",
        35 => "cubic_line",
        36 => "quadratic_polygon",
        37 => "triquadratic_pyramid",
        41 => "convex_point_set",
        42 => "polyhedron",
        51..=56 => "parametric_cell",
        60..=67 => "higher_order_cell",
        68..=74 => "lagrange_cell",
        75..=81 => "bezier_cell",
        _ => "unknown_cell_type",
    }
}

fn key_of(x: f64) -> u64 {
    // -0.0 and 0.0 are one part; NaN has one key.
    if x == 0.0 {
        0
    } else if x.is_nan() {
        f64::NAN.to_bits()
    } else {
        x.to_bits()
    }
}

fn cell_err(path: &Path, cell: usize, msg: impl Into<String>) -> IngestError {
    IngestError::Cell {
        path: path.into(),
        cell,
        msg: msg.into(),
    }
}

/// Checks the piece's sizes against each other. `offsets`/`conn` consistency is checked here
/// too, so the rest can index freely.
pub(crate) fn check_piece(path: &Path, p: &RawPiece) -> Result<(), IngestError> {
    let ncells = p.types.len();
    let npts = p.points.len();
    let mal = |msg: String| IngestError::Malformed {
        path: path.into(),
        offset: 0,
        msg,
    };
    if p.offsets.len() != ncells + 1 {
        return Err(mal(format!(
            "{} cell offsets for {} cell types",
            p.offsets.len().saturating_sub(1),
            ncells
        )));
    }
    if p.offsets[0] != 0 {
        return Err(cell_err(path, 0, "offsets do not start at 0"));
    }
    for i in 0..ncells {
        if p.offsets[i + 1] < p.offsets[i] {
            return Err(cell_err(
                path,
                i,
                format!(
                    "offsets decrease ({} then {})",
                    p.offsets[i],
                    p.offsets[i + 1]
                ),
            ));
        }
    }
    if p.offsets[ncells] > p.conn.len() {
        return Err(cell_err(
            path,
            ncells.saturating_sub(1),
            format!(
                "offset {} beyond the {} connectivity entries",
                p.offsets[ncells],
                p.conn.len()
            ),
        ));
    }
    if let Some(k) = p.conn.iter().position(|&v| v as usize >= npts) {
        return Err(mal(format!(
            "connectivity entry {k} = {} is not below the point count {npts}",
            p.conn[k]
        )));
    }
    for a in &p.arrays {
        let n = match a.assoc {
            Association::Point => npts,
            Association::Cell => ncells,
        };
        if a.components == 0 || Some(a.values.len()) != n.checked_mul(a.components) {
            return Err(IngestError::Array {
                path: path.into(),
                array: a.name.clone(),
                offset: 0,
                msg: format!(
                    "{} values for {n} tuples of {} components",
                    a.values.len(),
                    a.components
                ),
            });
        }
    }
    let chk = |name: &str, len: Option<usize>, n: usize| match len {
        Some(l) if l != n => Err(IngestError::Array {
            path: path.into(),
            array: name.into(),
            offset: 0,
            msg: format!("{l} values for {n} tuples"),
        }),
        _ => Ok(()),
    };
    chk("global ids", p.global_ids.as_ref().map(Vec::len), npts)?;
    chk("vtkGhostType", p.ghost.as_ref().map(Vec::len), ncells)?;
    chk("clusters_by array", p.split.as_ref().map(Vec::len), ncells)?;
    Ok(())
}

/// Turns one piece into clusters with ids `base_id`, `base_id + 1`, … (one per distinct value
/// of the split array, in increasing order; one cluster without a split).
pub(crate) fn assemble(
    path: &Path,
    p: RawPiece,
    base_id: u32,
    skip_unsupported: bool,
) -> Result<Assembled, IngestError> {
    check_piece(path, &p)?;
    let mut out = Assembled::default();
    let ncells = p.types.len();
    // cells per cluster slot per type, in file order
    let mut slots: BTreeMap<(u8, u64), [Vec<usize>; 4]> = BTreeMap::new();
    let mut order_keys: Vec<(f64, u64)> = Vec::new();
    for i in 0..ncells {
        if p.ghost.as_ref().is_some_and(|g| g[i]) {
            out.ghost_cells_dropped += 1;
            continue;
        }
        let t = p.types[i];
        let nv = p.offsets[i + 1] - p.offsets[i];
        match classify(t) {
            Kind::Volume(et, _) => {
                if nv != et.num_vertices() {
                    return Err(cell_err(
                        path,
                        i,
                        format!(
                            "VTK type {t} ({}) needs {} vertices, has {nv}",
                            et.name(),
                            et.num_vertices()
                        ),
                    ));
                }
                let key = match &p.split {
                    Some(s) => {
                        let k = key_of(s[i]);
                        (0u8, k)
                    }
                    None => (0u8, 0u64),
                };
                let e = slots.entry(key).or_insert_with(|| {
                    order_keys.push((p.split.as_ref().map_or(0.0, |s| s[i]), key.1));
                    Default::default()
                });
                e[et as usize].push(i);
            }
            Kind::Lower(name) => {
                out.skipped_cells += 1;
                *out.skipped_by_kind.entry(name.to_string()).or_default() += 1;
            }
            Kind::Unsupported(name) => {
                if !skip_unsupported {
                    return Err(IngestError::UnsupportedCell {
                        path: path.into(),
                        cell: i,
                        vtk_type: t,
                        kind: name.into(),
                    });
                }
                out.skipped_cells += 1;
                *out.skipped_by_kind.entry(name.to_string()).or_default() += 1;
            }
        }
    }
    order_keys.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut map = vec![u32::MAX; p.points.len()];
    for (slot_idx, &(_, k)) in order_keys.iter().enumerate() {
        let Some(lists) = slots.get(&(0, k)) else {
            continue;
        };
        let id = match (p.cluster_id, &p.split) {
            (Some(cid), None) => cid,
            _ => base_id
                .checked_add(slot_idx as u32)
                .ok_or_else(|| IngestError::TooLarge {
                    path: path.into(),
                    msg: "cluster id overflow".into(),
                })?,
        };
        out.clusters
            .push(build_cluster(path, &p, lists, &mut map, id)?);
    }
    Ok(out)
}

fn build_cluster(
    path: &Path,
    p: &RawPiece,
    lists: &[Vec<usize>; 4],
    map: &mut [u32],
    id: u32,
) -> Result<Cluster, IngestError> {
    for t in ElemType::ALL {
        if lists[t as usize].len() > ElemType::MAX_PER_TYPE {
            return Err(IngestError::TooLarge {
                path: path.into(),
                msg: format!(
                    "{} {}s in one cluster (max {})",
                    lists[t as usize].len(),
                    t.name(),
                    ElemType::MAX_PER_TYPE
                ),
            });
        }
    }
    let cell_verts = |i: usize| &p.conn[p.offsets[i]..p.offsets[i + 1]];
    let mut used: Vec<u32> = Vec::new();
    for l in lists {
        for &i in l {
            for &v in cell_verts(i) {
                if map[v as usize] == u32::MAX {
                    map[v as usize] = 0;
                    used.push(v);
                }
            }
        }
    }
    used.sort_unstable();
    for (k, &v) in used.iter().enumerate() {
        map[v as usize] = k as u32;
    }
    let mut c = Cluster::new(id);
    c.positions = used.iter().map(|&v| p.points[v as usize]).collect();
    let mut buf = [0u32; 8];
    for t in ElemType::ALL {
        for &i in &lists[t as usize] {
            let vs = cell_verts(i);
            let perm = match classify(p.types[i]) {
                Kind::Volume(_, perm) => perm,
                _ => None,
            };
            for k in 0..vs.len() {
                let src = perm.map_or(k, |pm| pm[k]);
                buf[k] = map[vs[src] as usize];
            }
            c.elements.push(t, &buf[..vs.len()]);
        }
    }
    match &p.global_ids {
        Some(g) => {
            c.global_ids = used.iter().map(|&v| g[v as usize]).collect();
            c.global_id_source = GlobalIdSource::File;
        }
        None => c.derive_global_ids_from_positions(),
    }
    let order: Vec<usize> = lists.iter().flatten().copied().collect();
    for a in &p.arrays {
        let nc = a.components;
        let mut values = Vec::new();
        match a.assoc {
            Association::Point => {
                for &v in &used {
                    let s = v as usize * nc;
                    values.extend_from_slice(&a.values[s..s + nc]);
                }
            }
            Association::Cell => {
                for &i in &order {
                    values.extend_from_slice(&a.values[i * nc..i * nc + nc]);
                }
            }
        }
        c.fields.push(Field {
            name: a.name.clone(),
            association: a.assoc,
            components: nc,
            values,
        });
    }
    for &v in &used {
        map[v as usize] = u32::MAX;
    }
    Ok(c)
}
