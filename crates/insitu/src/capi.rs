//! The C ABI (`include/shellmarch_insitu.h`; Fortran: `fortran/shellmarch_insitu.f90`).
//!
//! Every function returns a status (`0` ok; see `SHELLMARCH_*` in the header) and never
//! unwinds into the caller: a panic becomes `SHELLMARCH_EPANIC`. The message of the last failed
//! call on a session is [`shellmarch_session_error`]. Arrays are borrowed for the duration of
//! the call only.

#![allow(clippy::missing_safety_doc)]

use crate::{
    Association, Backend, Config, Connectivity, Error, Frame, Mode, Part, Positions, Session, View,
    ViewBuilder,
};
use std::ffi::{c_char, c_double, c_float, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;

pub const SHELLMARCH_OK: i32 = 0;
/// Bad solver input (an array's length, an index, a non-finite coordinate, a cell type).
pub const SHELLMARCH_EINPUT: i32 = 1;
/// Another rank failed (its message is this session's error).
pub const SHELLMARCH_EOTHER_RANK: i32 = 2;
/// Rendering or writing failed.
pub const SHELLMARCH_ERENDER: i32 = 3;
/// A null pointer, no mesh yet, an unknown name or value.
pub const SHELLMARCH_EUSAGE: i32 = 4;
/// A bug: a panic was caught.
pub const SHELLMARCH_EPANIC: i32 = 5;

/// A session and the message of its last failed call.
pub struct CSession {
    session: Option<Session>,
    error: CString,
    pending: Vec<OwnedPart>,
}

/// A rendered frame.
pub struct CFrame(Frame);

/// A view being built.
pub struct CView(ViewBuilder);

/// A part's arrays, copied from the caller at `add_part` (the C caller need not keep them
/// until `set_mesh`).
struct OwnedPart {
    id: u32,
    xyz64: Vec<f64>,
    xyz32: Vec<f32>,
    cells: Vec<i64>,
    offsets: Vec<i64>,
    types: Vec<u8>,
    gids: Option<Vec<u64>>,
    ghost: Option<Vec<u8>>,
}

fn code(e: &Error) -> i32 {
    match e {
        Error::Length { .. }
        | Error::Index { .. }
        | Error::NotFinite { .. }
        | Error::CellType { .. }
        | Error::Offsets { .. }
        | Error::PartCount { .. }
        | Error::TopologyChanged { .. }
        | Error::Field { .. } => SHELLMARCH_EINPUT,
        Error::OtherRank { .. } => SHELLMARCH_EOTHER_RANK,
        Error::NoMesh | Error::View { .. } | Error::Env { .. } | Error::Scene(_) => {
            SHELLMARCH_EUSAGE
        }
        _ => SHELLMARCH_ERENDER,
    }
}

fn set_error(s: &mut CSession, msg: String) {
    s.error = CString::new(msg.replace('\0', " ")).unwrap_or_default();
}

/// Runs `f` on the session behind `s`, storing an error's chain as its message.
unsafe fn with_session(
    s: *mut CSession,
    f: impl FnOnce(&mut CSession) -> Result<(), (i32, String)>,
) -> i32 {
    let Some(s) = s.as_mut() else {
        return SHELLMARCH_EUSAGE;
    };
    let r = catch_unwind(AssertUnwindSafe(|| f(s)));
    match r {
        Ok(Ok(())) => {
            s.error = CString::default();
            SHELLMARCH_OK
        }
        Ok(Err((c, m))) => {
            set_error(s, m);
            c
        }
        Err(p) => {
            let m = p
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_default();
            set_error(s, format!("internal error (panic): {m}"));
            SHELLMARCH_EPANIC
        }
    }
}

fn err(e: Error) -> (i32, String) {
    (code(&e), shellmarch_render::backend::error_chain(&e))
}

fn usage(m: &str) -> (i32, String) {
    (SHELLMARCH_EUSAGE, m.into())
}

fn session(s: &mut CSession) -> Result<&mut Session, (i32, String)> {
    s.session
        .as_mut()
        .ok_or_else(|| usage("the session could not be created"))
}

unsafe fn slice<'a, T>(p: *const T, n: i64, what: &str) -> Result<&'a [T], (i32, String)> {
    if n < 0 {
        return Err((SHELLMARCH_EINPUT, format!("`{what}`: negative count {n}")));
    }
    if n == 0 {
        return Ok(&[]);
    }
    if p.is_null() {
        return Err((SHELLMARCH_EUSAGE, format!("`{what}`: null pointer")));
    }
    Ok(std::slice::from_raw_parts(p, n as usize))
}

unsafe fn cstr<'a>(p: *const c_char, what: &str) -> Result<&'a str, (i32, String)> {
    if p.is_null() {
        return Err(usage(&format!("`{what}`: null pointer")));
    }
    CStr::from_ptr(p)
        .to_str()
        .map_err(|_| usage(&format!("`{what}`: not UTF-8")))
}

fn config(backend: i32, threads: i32) -> Result<Config, (i32, String)> {
    let backend = match backend {
        0 => Backend::Auto,
        1 => Backend::Vulkan,
        2 => Backend::Cpu,
        b => {
            return Err(usage(&format!(
                "backend {b}: expected 0 (auto), 1 (vulkan), 2 (cpu)"
            )))
        }
    };
    Ok(Config {
        backend,
        threads: (threads > 0).then_some(threads as usize),
        ..Config::default()
    })
}

unsafe fn new_session(
    out: *mut *mut CSession,
    make: impl FnOnce() -> Result<Session, (i32, String)>,
) -> i32 {
    if out.is_null() {
        return SHELLMARCH_EUSAGE;
    }
    let mut s = Box::new(CSession {
        session: None,
        error: CString::default(),
        pending: Vec::new(),
    });
    let code = with_session(&mut *s, |s| {
        s.session = Some(make()?);
        Ok(())
    });
    *out = Box::into_raw(s);
    code
}

/// Creates a session on a duplicate of the MPI communicator whose Fortran handle is `comm`
/// (`MPI_Comm_c2f(MPI_COMM_WORLD)` in C, `MPI_COMM_WORLD` in Fortran). `backend`: 0 auto,
/// 1 vulkan, 2 cpu; `threads`: the session's thread count (0: one per core). `*out` is set
/// even on failure (then the error is its message); free it with `shellmarch_session_free`.
#[cfg(feature = "mpi")]
#[no_mangle]
pub unsafe extern "C" fn shellmarch_session_new(
    comm: i32,
    backend: i32,
    threads: i32,
    out: *mut *mut CSession,
) -> i32 {
    new_session(out, || {
        use mpi::raw::FromRaw;
        if !mpi::environment::is_initialized() || mpi::environment::is_finalized() {
            return Err(usage("MPI is not initialised (or already finalised)"));
        }
        let cfg = config(backend, threads)?;
        // The solver's communicator is only read: duplicated here, the duplicate owned (and
        // freed) by the session.
        let theirs = mpi::ffi::MPI_Comm_f2c(comm);
        let mut dup = std::mem::MaybeUninit::<mpi::ffi::MPI_Comm>::uninit();
        if mpi::ffi::MPI_Comm_dup(theirs, dup.as_mut_ptr()) != 0 {
            return Err(usage(&format!(
                "MPI_Comm_dup of communicator {comm} failed"
            )));
        }
        let mine = shellmarch_composite::MpiComm::from_world(
            mpi::topology::SimpleCommunicator::from_raw(dup.assume_init()),
        );
        Session::with_comm(Box::new(mine), cfg).map_err(err)
    })
}

/// Creates a single-process session (this build has no MPI). `backend`: 0 auto, 1 vulkan,
/// 2 cpu; `threads`: the session's thread count (0: one per core). `*out` is set even on
/// failure (then the error is its message); free it with `shellmarch_session_free`.
#[cfg(not(feature = "mpi"))]
#[no_mangle]
pub unsafe extern "C" fn shellmarch_session_new(
    backend: i32,
    threads: i32,
    out: *mut *mut CSession,
) -> i32 {
    new_session(out, || {
        Session::with_comm(Box::new(crate::LocalComm), config(backend, threads)?).map_err(err)
    })
}

/// 1 when this library was built with MPI (then `shellmarch_session_new` takes a
/// communicator), else 0.
#[no_mangle]
pub extern "C" fn shellmarch_has_mpi() -> i32 {
    cfg!(feature = "mpi") as i32
}

/// The message of the session's last failed call ("" after a successful one). Valid until the
/// next call on the session.
#[no_mangle]
pub unsafe extern "C" fn shellmarch_session_error(s: *const CSession) -> *const c_char {
    match s.as_ref() {
        Some(s) => s.error.as_ptr(),
        None => c"null session".as_ptr(),
    }
}

/// Copies the length of the last error message plus one into `*len` and up to `cap` bytes of
/// it (NUL-terminated when it fits) into `buf` (for Fortran).
#[no_mangle]
pub unsafe extern "C" fn shellmarch_session_error_copy(
    s: *const CSession,
    buf: *mut c_char,
    cap: i64,
) -> i64 {
    let Some(s) = s.as_ref() else { return 0 };
    let b = s.error.as_bytes_with_nul();
    if !buf.is_null() && cap > 0 {
        let n = b.len().min(cap as usize);
        std::ptr::copy_nonoverlapping(b.as_ptr() as *const c_char, buf, n);
        *buf.add(n - 1) = 0;
    }
    b.len() as i64
}

/// Adds a part for the next `shellmarch_session_set_mesh` (the arrays are copied now).
/// `xyz`: `3 × npoints` coordinates, `double` (`precision` 8) or `float` (4). Cells VTK style:
/// `types[ncells]` (10 tet, 11 voxel, 12 hex, 13 wedge, 14 pyramid), `offsets[ncells + 1]` from
/// 0 into `cells`. `global_ids` (`npoints`) and `ghost` (`ncells`, non-zero: not rendered) may
/// be null.
#[no_mangle]
pub unsafe extern "C" fn shellmarch_session_add_part(
    s: *mut CSession,
    id: u32,
    npoints: i64,
    xyz: *const std::ffi::c_void,
    precision: i32,
    ncells: i64,
    cells: *const i64,
    offsets: *const i64,
    types: *const u8,
    global_ids: *const u64,
    ghost: *const u8,
) -> i32 {
    with_session(s, |s| {
        session(s)?;
        let n3 = npoints.checked_mul(3).unwrap_or(-1);
        let (xyz64, xyz32) = match precision {
            8 => (
                slice(xyz as *const c_double, n3, "xyz")?.to_vec(),
                Vec::new(),
            ),
            4 => (
                Vec::new(),
                slice(xyz as *const c_float, n3, "xyz")?.to_vec(),
            ),
            p => {
                return Err(usage(&format!(
                    "precision {p}: expected 8 (double) or 4 (float)"
                )))
            }
        };
        let offsets = slice(offsets, ncells.checked_add(1).unwrap_or(-1), "offsets")?.to_vec();
        let ncon = offsets.last().copied().unwrap_or(0);
        let cells = slice(cells, ncon.max(0), "cells")?.to_vec();
        let types = slice(types, ncells, "types")?.to_vec();
        let gids = (!global_ids.is_null())
            .then(|| slice(global_ids, npoints, "global_ids").map(<[u64]>::to_vec))
            .transpose()?;
        let ghost = (!ghost.is_null())
            .then(|| slice(ghost, ncells, "ghost").map(<[u8]>::to_vec))
            .transpose()?;
        s.pending.push(OwnedPart {
            id,
            xyz64,
            xyz32,
            cells,
            offsets,
            types,
            gids,
            ghost,
        });
        Ok(())
    })
}

fn parts(p: &[OwnedPart]) -> Vec<Part<'_>> {
    p.iter()
        .map(|o| Part {
            id: o.id,
            positions: if o.xyz32.is_empty() {
                Positions::F64(&o.xyz64)
            } else {
                Positions::F32(&o.xyz32)
            },
            connectivity: Connectivity::Vtk {
                cells: &o.cells,
                offsets: &o.offsets,
                types: &o.types,
            },
            global_ids: o.gids.as_deref(),
            ghost: o.ghost.as_deref(),
        })
        .collect()
}

/// Hands the parts added since the last call to the session (collective): validation,
/// topology and BVH are built once. The added parts are cleared either way.
#[no_mangle]
pub unsafe extern "C" fn shellmarch_session_set_mesh(s: *mut CSession) -> i32 {
    with_session(s, |s| {
        let pending = std::mem::take(&mut s.pending);
        session(s)?.set_mesh(&parts(&pending)).map_err(err)
    })
}

/// Moves the vertices (collective): the parts added since the last call, with the same
/// connectivity as at `set_mesh` and new positions.
#[no_mangle]
pub unsafe extern "C" fn shellmarch_session_set_positions(s: *mut CSession) -> i32 {
    with_session(s, |s| {
        let pending = std::mem::take(&mut s.pending);
        session(s)?.set_positions(&parts(&pending)).map_err(err)
    })
}

/// Replaces the rendered field (collective). `association`: 0 per vertex, 1 per cell;
/// `values`: every part's values one after the other (`n` in all).
#[no_mangle]
pub unsafe extern "C" fn shellmarch_session_set_field(
    s: *mut CSession,
    name: *const c_char,
    association: i32,
    values: *const c_double,
    n: i64,
) -> i32 {
    with_session(s, |s| {
        let name = cstr(name, "name")?.to_string();
        let assoc = match association {
            0 => Association::Point,
            1 => Association::Cell,
            a => {
                return Err(usage(&format!(
                    "association {a}: expected 0 (point) or 1 (cell)"
                )))
            }
        };
        let v = slice(values, n, "values")?;
        let ses = session(s)?;
        let sizes = ses.part_sizes(assoc);
        let total: usize = sizes.iter().sum();
        // A short or long array: the session's own check names it (on every rank).
        let chunks: Vec<&[f64]> = if v.len() == total {
            let mut at = 0;
            sizes
                .iter()
                .map(|&k| {
                    at += k;
                    &v[at - k..at]
                })
                .collect()
        } else {
            vec![v]
        };
        ses.set_field(&name, assoc, &chunks).map_err(err)
    })
}

/// The value of counter `name` (`topology_builds`, `bvh_builds`, `bvh_refits`, `scalar_updates`,
/// `position_updates`, `device_uploads`, `device_scalar_uploads`, `frames`), or -1.
#[no_mangle]
pub unsafe extern "C" fn shellmarch_session_counter(
    s: *const CSession,
    name: *const c_char,
) -> i64 {
    let (Some(s), false) = (s.as_ref(), name.is_null()) else {
        return -1;
    };
    let Some(ses) = &s.session else { return -1 };
    let c = ses.counters();
    match CStr::from_ptr(name).to_str().unwrap_or("") {
        "topology_builds" => c.topology_builds as i64,
        "bvh_builds" => c.bvh_builds as i64,
        "bvh_refits" => c.bvh_refits as i64,
        "scalar_updates" => c.scalar_updates as i64,
        "position_updates" => c.position_updates as i64,
        "device_uploads" => c.device_uploads as i64,
        "device_scalar_uploads" => c.device_scalar_uploads as i64,
        "frames" => c.frames as i64,
        _ => -1,
    }
}

/// Frees a session (null is ignored).
#[no_mangle]
pub unsafe extern "C" fn shellmarch_session_free(s: *mut CSession) {
    if !s.is_null() {
        drop(Box::from_raw(s));
    }
}

/// A new view with the defaults (512 × 512, framing the mesh, "Cool to Warm", volume mode).
#[no_mangle]
pub extern "C" fn shellmarch_view_new() -> *mut CView {
    Box::into_raw(Box::new(CView(View::builder())))
}

unsafe fn edit_view(v: *mut CView, f: impl FnOnce(ViewBuilder) -> ViewBuilder) -> i32 {
    let Some(v) = v.as_mut() else {
        return SHELLMARCH_EUSAGE;
    };
    let b = std::mem::take(&mut v.0);
    match catch_unwind(AssertUnwindSafe(|| f(b))) {
        Ok(b) => {
            v.0 = b;
            SHELLMARCH_OK
        }
        Err(_) => SHELLMARCH_EPANIC,
    }
}

/// Sets the camera: `eye[3]`, `target[3]`, z up.
#[no_mangle]
pub unsafe extern "C" fn shellmarch_view_camera(
    v: *mut CView,
    eye: *const c_double,
    target: *const c_double,
) -> i32 {
    let (Ok(e), Ok(t)) = (slice(eye, 3, "eye"), slice(target, 3, "target")) else {
        return SHELLMARCH_EUSAGE;
    };
    let (e, t) = ([e[0], e[1], e[2]], [t[0], t[1], t[2]]);
    edit_view(v, |b| b.camera(e, t))
}

/// Image size in pixels.
#[no_mangle]
pub unsafe extern "C" fn shellmarch_view_size(v: *mut CView, width: u32, height: u32) -> i32 {
    edit_view(v, |b| b.size(width, height))
}

/// Scalar range of the transfer function.
#[no_mangle]
pub unsafe extern "C" fn shellmarch_view_range(v: *mut CView, lo: c_double, hi: c_double) -> i32 {
    edit_view(v, |b| b.range(lo, hi))
}

/// A named colormap (e.g. "Cool to Warm").
#[no_mangle]
pub unsafe extern "C" fn shellmarch_view_preset(v: *mut CView, name: *const c_char) -> i32 {
    let Ok(n) = cstr(name, "name") else {
        return SHELLMARCH_EUSAGE;
    };
    let n = n.to_string();
    edit_view(v, |b| b.preset(&n))
}

/// Unit distance of the transfer function's opacity.
#[no_mangle]
pub unsafe extern "C" fn shellmarch_view_unit_distance(v: *mut CView, d: c_double) -> i32 {
    edit_view(v, |b| b.unit_distance(d))
}

/// Sampling step of the volume mode.
#[no_mangle]
pub unsafe extern "C" fn shellmarch_view_step(v: *mut CView, step: c_double) -> i32 {
    edit_view(v, |b| b.step(step))
}

/// Mode: 0 volume, 1 exact, 2 path length, 3 element count.
#[no_mangle]
pub unsafe extern "C" fn shellmarch_view_mode(v: *mut CView, mode: i32) -> i32 {
    let m = match mode {
        0 => Mode::Volume,
        1 => Mode::Exact,
        2 => Mode::PathLength,
        3 => Mode::ElementCount,
        _ => return SHELLMARCH_EUSAGE,
    };
    edit_view(v, |b| b.mode(m))
}

/// Frees a view (null is ignored).
#[no_mangle]
pub unsafe extern "C" fn shellmarch_view_free(v: *mut CView) {
    if !v.is_null() {
        drop(Box::from_raw(v));
    }
}

/// Renders `v` (collective); `*out` gets the frame (free it with `shellmarch_frame_free`).
#[no_mangle]
pub unsafe extern "C" fn shellmarch_session_render(
    s: *mut CSession,
    v: *const CView,
    out: *mut *mut CFrame,
) -> i32 {
    if out.is_null() {
        return SHELLMARCH_EUSAGE;
    }
    *out = std::ptr::null_mut();
    with_session(s, |s| {
        let v = v.as_ref().ok_or_else(|| usage("null view"))?;
        // Checked on every rank alike (the same view), so no agreement is needed here.
        let view = v.0.clone().build().map_err(err)?;
        let f = session(s)?.render(&view).map_err(err)?;
        *out = Box::into_raw(Box::new(CFrame(f)));
        Ok(())
    })
}

fn image(f: *const CFrame) -> Option<&'static crate::Image> {
    // The frame outlives the returned pointer's use by contract (until shellmarch_frame_free).
    unsafe { f.as_ref().and_then(|f| f.0.image.as_ref()) }
}

/// Image width (0 on ranks other than 0).
#[no_mangle]
pub extern "C" fn shellmarch_frame_width(f: *const CFrame) -> u32 {
    image(f).map_or(0, |i| i.width)
}

/// Image height (0 on ranks other than 0).
#[no_mangle]
pub extern "C" fn shellmarch_frame_height(f: *const CFrame) -> u32 {
    image(f).map_or(0, |i| i.height)
}

/// Premultiplied linear RGBA, 4 floats per pixel, rows from the top (null on ranks other
/// than 0).
#[no_mangle]
pub extern "C" fn shellmarch_frame_rgba(f: *const CFrame) -> *const c_float {
    image(f).map_or(std::ptr::null(), |i| i.rgba.as_ptr() as *const c_float)
}

/// Depth of the nearest fragment per pixel (+inf where none; null on ranks other than 0).
#[no_mangle]
pub extern "C" fn shellmarch_frame_depth(f: *const CFrame) -> *const c_float {
    image(f).map_or(std::ptr::null(), |i| i.depth.as_ptr())
}

/// Seconds of stage `name` on this rank (`frame`, `upload`, ...), or -1.
#[no_mangle]
pub unsafe extern "C" fn shellmarch_frame_timing(f: *const CFrame, name: *const c_char) -> f64 {
    let (Some(f), Ok(n)) = (f.as_ref(), cstr(name, "name")) else {
        return -1.0;
    };
    f.0.timings.get(n).copied().unwrap_or(-1.0)
}

/// Writes the frame as a PNG (rank 0; a no-op elsewhere); errors go to the session.
#[no_mangle]
pub unsafe extern "C" fn shellmarch_frame_write_png(
    s: *mut CSession,
    f: *const CFrame,
    path: *const c_char,
) -> i32 {
    with_session(s, |_| {
        let f = f.as_ref().ok_or_else(|| usage("null frame"))?;
        let p = cstr(path, "path")?;
        f.0.write_png(Path::new(p)).map(|_| ()).map_err(err)
    })
}

/// Frees a frame (null is ignored).
#[no_mangle]
pub unsafe extern "C" fn shellmarch_frame_free(f: *mut CFrame) {
    if !f.is_null() {
        drop(Box::from_raw(f));
    }
}
