//! Decoding one `<Piece>` of a `.vtu` under the read plan, from the descriptors `vtu.rs` scanned:
//! points, cells (offsets, connectivity, types) and the other arrays as concurrent rayon tasks.

use crate::assemble::RawPiece;
use crate::select::{self, ArrayInfo};
use crate::vtu::{PieceDesc, VtuDesc, CLUSTER_ID_ARRAY};
use crate::{IngestError, ReadOptions};
use shellmarch_mesh::Association;
use std::path::Path;

/// Decodes one `<Piece>` under the read plan: points, cells and the other arrays in parallel
/// (rayon tasks; each array's conversion is parallel too, see [`VtuDesc::values`]).
pub(crate) fn decode_piece(
    path: &Path,
    data: &[u8],
    d: &VtuDesc,
    p: &PieceDesc,
    opts: &ReadOptions,
) -> Result<RawPiece, IngestError> {
    let infos = p.infos();
    let plan = select::plan(path, &infos, opts)?;
    let npts = p.npoints;
    if npts > u32::MAX as u64 {
        return Err(IngestError::TooLarge {
            path: path.into(),
            msg: format!("{npts} points in one piece (max 2^32-1)"),
        });
    }
    let (points, (cells, arrays)) = rayon::join(
        || decode_points(path, data, d, p),
        || {
            rayon::join(
                || decode_cells(path, data, d, p),
                || decode_arrays(path, data, d, p, &infos, &plan),
            )
        },
    );
    let mut raw = arrays?;
    raw.points = points?;
    let (offsets, conn, types) = cells?;
    raw.offsets = offsets;
    raw.conn = conn;
    raw.types = types;
    // our own cluster id marker
    if let Some(a) = p
        .fdata
        .iter()
        .chain(&d.fdata)
        .find(|a| a.name == CLUSTER_ID_ARRAY)
    {
        let v = d.u64s(path, data, a, 1)?;
        raw.cluster_id = u32::try_from(v[0]).ok();
    }
    Ok(raw)
}

fn decode_points(
    path: &Path,
    data: &[u8],
    d: &VtuDesc,
    p: &PieceDesc,
) -> Result<Vec<[f64; 3]>, IngestError> {
    let npts = p.npoints;
    match &p.points {
        Some(a) => {
            if a.components != 3 {
                return Err(IngestError::Array {
                    path: path.into(),
                    array: "Points".into(),
                    offset: a.pos as u64,
                    msg: format!("NumberOfComponents={}, expected 3", a.components),
                });
            }
            let v = d.f64s(path, data, a, npts.saturating_mul(3))?;
            Ok(v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
        }
        None if npts == 0 => Ok(Vec::new()),
        None => Err(IngestError::Malformed {
            path: path.into(),
            offset: 0,
            msg: "piece without <Points>".into(),
        }),
    }
}

type Cells = (Vec<usize>, Vec<u32>, Vec<u32>);

fn decode_cells(
    path: &Path,
    data: &[u8],
    d: &VtuDesc,
    p: &PieceDesc,
) -> Result<Cells, IngestError> {
    let (npts, ncells) = (p.npoints, p.ncells);
    let find = |n: &str| p.cells.iter().find(|a| a.name == n);
    let (Some(ca), Some(oa), Some(ta)) = (find("connectivity"), find("offsets"), find("types"))
    else {
        if ncells == 0 {
            return Ok((vec![0], Vec::new(), Vec::new()));
        }
        return Err(IngestError::Malformed {
            path: path.into(),
            offset: 0,
            msg: "<Cells> needs connectivity, offsets and types arrays".into(),
        });
    };
    let (offs, types) = rayon::join(
        || d.u64s(path, data, oa, ncells),
        || d.u64s(path, data, ta, ncells),
    );
    let offs = offs?;
    let mut prev = 0u64;
    for (i, &o) in offs.iter().enumerate() {
        if o < prev {
            return Err(IngestError::Cell {
                path: path.into(),
                cell: i,
                msg: format!("offsets decrease ({prev} then {o})"),
            });
        }
        prev = o;
    }
    let total = offs.last().copied().unwrap_or(0);
    // connectivity length is the last offset (checked against the data when decoded)
    let conn64 = d.u64s(path, data, ca, total)?;
    if let Some((k, &v)) = conn64.iter().enumerate().find(|(_, &v)| v >= npts) {
        return Err(IngestError::Array {
            path: path.into(),
            array: "connectivity".into(),
            offset: ca.pos as u64,
            msg: format!("entry {k} = {v} is not below NumberOfPoints {npts}"),
        });
    }
    let conn: Vec<u32> = conn64.iter().map(|&v| v as u32).collect();
    drop(conn64);
    let mut offsets = Vec::with_capacity(offs.len() + 1);
    offsets.push(0);
    for (i, &o) in offs.iter().enumerate() {
        offsets.push(usize::try_from(o).map_err(|_| IngestError::Cell {
            path: path.into(),
            cell: i,
            msg: "offset overflow".into(),
        })?);
    }
    let mut t32 = Vec::with_capacity(ncells as usize);
    for (i, &t) in types?.iter().enumerate() {
        t32.push(u32::try_from(t).map_err(|_| IngestError::Cell {
            path: path.into(),
            cell: i,
            msg: format!("cell type {t}"),
        })?);
    }
    Ok((offsets, conn, t32))
}

/// The point and cell arrays the plan needs (global ids, ghost flags, the split array and the
/// requested fields), into a [`RawPiece`] without geometry.
fn decode_arrays(
    path: &Path,
    data: &[u8],
    d: &VtuDesc,
    p: &PieceDesc,
    infos: &[ArrayInfo],
    plan: &select::Plan,
) -> Result<RawPiece, IngestError> {
    let mut raw = RawPiece::default();
    for (i, info) in infos.iter().enumerate() {
        if !plan.needed(i) {
            continue;
        }
        let a = p.arr(i);
        let n = match info.assoc {
            Association::Point => p.npoints,
            Association::Cell => p.ncells,
        };
        let count = n
            .checked_mul(a.components as u64)
            .ok_or_else(|| IngestError::Array {
                path: path.into(),
                array: a.name.clone(),
                offset: a.pos as u64,
                msg: "size overflow".into(),
            })?;
        if plan.ids == Some(i) {
            raw.global_ids = Some(d.u64s(path, data, a, count)?);
            if plan.outputs[i].is_empty() {
                continue;
            }
        }
        let v = d.f64s(path, data, a, count)?;
        if plan.ghost == Some(i) {
            raw.ghost = Some(
                v.iter()
                    .map(|&g| g.is_finite() && (g as i64) & 1 == 1)
                    .collect(),
            );
        }
        if plan.split == Some(i) {
            raw.split = Some(v.chunks_exact(a.components).map(|c| c[0]).collect());
        }
        if !plan.outputs[i].is_empty() {
            raw.arrays
                .extend(select::outputs(info, &plan.outputs[i], v));
        }
    }
    Ok(raw)
}
