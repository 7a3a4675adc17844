//! The render server: one prepared scene per rank, held for the whole run, rendering the
//! states rank 0's front end asks for. Rank 0 broadcasts each request; every rank renders its
//! clusters and the deep compositor assembles the frame on rank 0, as `shellmarch render`
//! does. It runs on the thread that made the communicator (MPI calls stay there).

use crate::state::ViewState;
use crate::ViewError;
use serde::{Deserialize, Serialize};
use shellmarch_composite::{Comm, Image};
use shellmarch_render::backend::{PrepareSpec, PreparedScene};
use shellmarch_render::scene::{CameraSection, Scene};
use std::collections::BTreeMap;
use std::sync::mpsc::{Receiver, Sender};
use std::time::Instant;

/// Bins of the field histogram the panel draws under the transfer function.
pub const HISTOGRAM_BINS: usize = 64;

/// What the front end asks for.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub enum Msg {
    /// A frame of `state` at `1/reduce` of its size.
    Frame {
        id: u64,
        state: ViewState,
        reduce: u32,
    },
    /// The bounds of what `state`'s transfer function shows.
    VisibleBounds { state: ViewState },
    /// Every rank stops.
    Quit,
}

/// A rendered frame, on rank 0.
pub struct Rendered {
    pub id: u64,
    pub reduce: u32,
    pub state: ViewState,
    pub width: u32,
    pub height: u32,
    /// 8-bit sRGB RGBA over the background, rows from the top: the pixels `shellmarch
    /// render --png` writes.
    pub rgba8: Vec<u8>,
    /// The composited image (premultiplied linear RGBA, depth, fragments).
    pub image: Image,
    /// Seconds by stage on rank 0 (the backend's, and `frame` for the whole call).
    pub timings: BTreeMap<String, f64>,
    pub lost_segments: u64,
    pub fragments_max: u32,
    pub fragments_mean: f64,
}

pub enum Reply {
    Frame(Box<Rendered>),
    Bounds(Option<[f64; 6]>),
    /// A frame failed on some rank (every rank returns the error; the run ends).
    Failed(String),
}

/// Facts the panel shows, fixed for the run.
#[derive(Clone, Debug, Default)]
pub struct Info {
    pub backend: String,
    pub traversal: String,
    pub device: String,
    /// Why this backend and traversal (the scene's keys and the device-frame note).
    pub reason: String,
    pub ranks: usize,
    pub elements: u64,
    pub field: String,
    pub field_range: (f64, f64),
    /// Counts of the field's values in `HISTOGRAM_BINS` equal bins over `field_range`, all
    /// ranks together.
    pub histogram: Vec<u64>,
    /// Seconds to load and prepare (rank 0).
    pub prepare_s: f64,
}

pub struct Server {
    base: Scene,
    ps: PreparedScene,
    pub info: Info,
    /// The camera the view opens with (the scene's, or one framing the bounds).
    pub camera: CameraSection,
}

impl Server {
    /// Loads this rank's clusters of `scene` and prepares them (collective).
    pub fn new(scene: &Scene, comm: &dyn Comm, spec: PrepareSpec) -> Result<Server, ViewError> {
        let t0 = Instant::now();
        let (clusters, _) = shellmarch_render::load_rank_clusters(scene, comm)?;
        let elements = clusters
            .iter()
            .map(|c| c.elements.total() as u64)
            .sum::<u64>();
        let mut ps = PreparedScene::new(clusters, spec, comm)?;
        let g = ps.globals(comm)?;
        // Without a camera: frame what the transfer function shows (collective).
        let shown = match scene.camera {
            Some(_) => None,
            None => visible_bounds(&ps, comm, scene, g.field_range)?,
        };
        let camera = scene.camera.clone().unwrap_or_else(|| {
            let b = shown.unwrap_or(g.bounds);
            let c = shellmarch_render::camera::Camera::framing(&b, 512, 512);
            CameraSection {
                eye: c.eye,
                target: c.target,
                up: c.up,
                fovy_deg: c.fovy_deg,
                width: c.width,
                height: c.height,
            }
        });
        let histogram = histogram(&ps, g.field_range, comm);
        let elements = sum_u64(comm, elements);
        let b = ps.backend();
        let info = Info {
            backend: b.name().into(),
            traversal: b.traversal().into(),
            device: b.device().into(),
            reason: format!(
                "render.backend = {:?}, render.traversal = {:?}",
                scene.render.backend, scene.render.traversal
            )
            .to_lowercase(),
            ranks: comm.size(),
            elements,
            field: scene.mesh.field.clone(),
            field_range: g.field_range,
            histogram,
            prepare_s: t0.elapsed().as_secs_f64(),
        };
        Ok(Server {
            base: scene.clone(),
            ps,
            info,
            camera,
        })
    }

    /// The scene the view opened with.
    pub fn base(&self) -> &Scene {
        &self.base
    }

    fn frame(
        &mut self,
        comm: &dyn Comm,
        state: &ViewState,
        reduce: u32,
    ) -> Result<Option<Rendered>, ViewError> {
        let t0 = Instant::now();
        let scene = state.scene(&self.base, reduce);
        let spec = self
            .ps
            .frame_spec(&scene, (state.width, state.height), comm)?;
        let out = self.ps.render(&spec, comm)?;
        let rr = &self.ps.report;
        let lost = sum_u64(comm, rr.frame.lost_segments);
        let Some((mut img, _)) = out.image else {
            return Ok(None);
        };
        shellmarch_render::output_alpha(&mut img, spec.params.mode);
        let rgba8 = shellmarch_render::output::png_rgba8(&img, scene.render.background);
        let mut timings = rr.stages_s.clone();
        timings.insert("frame".into(), t0.elapsed().as_secs_f64());
        let n = img.fragments.len().max(1) as f64;
        Ok(Some(Rendered {
            id: 0,
            reduce,
            state: state.clone(),
            width: img.width,
            height: img.height,
            fragments_max: img.fragments.iter().copied().max().unwrap_or(0),
            fragments_mean: img.fragments.iter().map(|&x| x as f64).sum::<f64>() / n,
            rgba8,
            image: img,
            timings,
            lost_segments: lost,
        }))
    }

    /// The box around what `state`'s transfer function shows, all ranks, on rank 0.
    fn visible_bounds(
        &mut self,
        comm: &dyn Comm,
        state: &ViewState,
    ) -> Result<Option<[f64; 6]>, ViewError> {
        let scene = state.scene(&self.base, 1);
        let g = self.ps.globals(comm)?;
        visible_bounds(&self.ps, comm, &scene, g.field_range)
    }

    /// Rank 0: serves `requests` (the newest frame first; older queued frames are dropped)
    /// until `Quit` or the front end hangs up, broadcasting each to the other ranks.
    pub fn serve_root(
        &mut self,
        comm: &dyn Comm,
        requests: Receiver<Msg>,
        replies: Sender<Reply>,
    ) -> Result<(), ViewError> {
        let mut pending: Option<Msg> = None;
        loop {
            let msg = next_request(&requests, &mut pending);
            if comm.size() > 1 {
                let bytes = serde_json::to_vec(&msg).expect("messages serialise");
                comm.broadcast(&bytes);
            }
            match self.handle(comm, &msg) {
                Ok(Some(r)) => {
                    if replies.send(r).is_err() {
                        // The front end is gone: stop the others on the next message.
                        continue;
                    }
                }
                Ok(None) => return Ok(()),
                Err(e) => {
                    let _ = replies.send(Reply::Failed(e.to_string()));
                    return Err(e);
                }
            }
        }
    }

    /// Ranks other than 0: render what rank 0 broadcasts until it says quit.
    pub fn serve_other(&mut self, comm: &dyn Comm) -> Result<(), ViewError> {
        loop {
            let bytes = comm.broadcast(&[]);
            let msg: Msg = serde_json::from_slice(&bytes).map_err(|e| ViewError::Rank {
                rank: 0,
                message: format!("unreadable request: {e}"),
            })?;
            if self.handle(comm, &msg)?.is_none() {
                return Ok(());
            }
        }
    }

    /// One request on every rank; `None` at quit.
    fn handle(&mut self, comm: &dyn Comm, msg: &Msg) -> Result<Option<Reply>, ViewError> {
        match msg {
            Msg::Quit => Ok(None),
            Msg::Frame { id, state, reduce } => {
                let f = self.frame(comm, state, *reduce)?;
                Ok(Some(match f {
                    Some(mut r) => {
                        r.id = *id;
                        Reply::Frame(Box::new(r))
                    }
                    None => Reply::Failed("rank 0's frame has no image".into()),
                }))
            }
            Msg::VisibleBounds { state } => {
                Ok(Some(Reply::Bounds(self.visible_bounds(comm, state)?)))
            }
        }
    }
}

/// The next request to serve: `pending` (a message found while draining) first, else the
/// next one from the front end (its hang-up reads as quit). Queued frames are drained: a newer
/// frame replaces an older one (the front end waits for the newest id); any other message
/// found behind a frame is kept in `pending` for the next turn, so a frame is never dropped
/// for a bounds request or quit.
fn next_request(requests: &Receiver<Msg>, pending: &mut Option<Msg>) -> Msg {
    let mut msg = match pending.take() {
        Some(m) => m,
        None => requests.recv().unwrap_or(Msg::Quit),
    };
    while matches!(msg, Msg::Frame { .. }) {
        match requests.try_recv() {
            Ok(m @ Msg::Frame { .. }) => msg = m,
            Ok(m) => {
                *pending = Some(m);
                break;
            }
            Err(std::sync::mpsc::TryRecvError::Empty) => break,
            Err(std::sync::mpsc::TryRecvError::Disconnected) => {
                *pending = Some(Msg::Quit);
                break;
            }
        }
    }
    msg
}

/// Sum of `v` over ranks, on rank 0 (its own value elsewhere).
fn sum_u64(comm: &dyn Comm, v: u64) -> u64 {
    let size = comm.size();
    if size == 1 {
        return v;
    }
    if comm.rank() == 0 {
        let mut recv = vec![0u8; 8 * size];
        comm.gather_v(&v.to_le_bytes(), Some((&mut recv, &vec![8; size])));
        recv.chunks_exact(8)
            .map(|c| u64::from_le_bytes(c.try_into().expect("8")))
            .sum()
    } else {
        comm.gather_v(&v.to_le_bytes(), None);
        v
    }
}

/// The field's histogram over `range`, every rank's values together, on rank 0.
fn histogram(ps: &PreparedScene, range: (f64, f64), comm: &dyn Comm) -> Vec<u64> {
    let mut h = vec![0u64; HISTOGRAM_BINS];
    let w = range.1 - range.0;
    for c in ps.clusters() {
        for &s in &c.scalar {
            if s.is_finite() {
                let x = if w > 0.0 { (s - range.0) / w } else { 0.5 };
                let k =
                    ((x * HISTOGRAM_BINS as f64) as isize).clamp(0, HISTOGRAM_BINS as isize - 1);
                h[k as usize] += 1;
            }
        }
    }
    let size = comm.size();
    if size == 1 {
        return h;
    }
    let mine: Vec<u8> = h.iter().flat_map(|x| x.to_le_bytes()).collect();
    let n = mine.len();
    if comm.rank() == 0 {
        let mut recv = vec![0u8; n * size];
        comm.gather_v(&mine, Some((&mut recv, &vec![n; size])));
        let mut out = vec![0u64; HISTOGRAM_BINS];
        for r in recv.chunks_exact(n) {
            for (k, c) in r.chunks_exact(8).enumerate() {
                out[k] += u64::from_le_bytes(c.try_into().expect("8"));
            }
        }
        out
    } else {
        comm.gather_v(&mine, None);
        h
    }
}

/// The box around the vertices whose value the transfer function of `scene` gives a non-zero
/// opacity (cell fields: the clusters it does not make invisible), all ranks, on rank 0
/// (collective; `None` elsewhere and when nothing is visible).
fn visible_bounds(
    ps: &PreparedScene,
    comm: &dyn Comm,
    scene: &Scene,
    field_range: (f64, f64),
) -> Result<Option<[f64; 6]>, ViewError> {
    let tf = shellmarch_render::transfer_function(scene, field_range);
    let mut b = [
        f64::INFINITY,
        f64::INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NEG_INFINITY,
        f64::NEG_INFINITY,
    ];
    let mut grow = |p: &[f64; 3]| {
        for k in 0..3 {
            b[k] = b[k].min(p[k]);
            b[k + 3] = b[k + 3].max(p[k]);
        }
    };
    for c in ps.clusters() {
        if c.invisible(&tf) {
            continue;
        }
        if c.association == shellmarch_mesh::Association::Point
            && c.scalar.len() == c.cluster.positions.len()
        {
            for (p, &s) in c.cluster.positions.iter().zip(&c.scalar) {
                if tf.eval(s).1 > 0.0 {
                    grow(p);
                }
            }
        } else {
            grow(&[c.bounds[0], c.bounds[1], c.bounds[2]]);
            grow(&[c.bounds[3], c.bounds[4], c.bounds[5]]);
        }
    }
    // Every rank's box, reduced (the render's own min/max reduction); the answer is rank 0's.
    let (lo, hi) = b.split_at_mut(3);
    shellmarch_render::all_reduce_minmax(comm, lo, hi);
    if comm.rank() != 0 {
        return Ok(None);
    }
    let out = b;
    Ok((out[0] <= out[3]).then_some(out))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(id: u64) -> Msg {
        Msg::Frame {
            id,
            state: crate::state::tests::state(),
            reduce: 1,
        }
    }

    fn id(m: &Msg) -> Option<u64> {
        match m {
            Msg::Frame { id, .. } => Some(*id),
            _ => None,
        }
    }

    /// Queued frames collapse to the newest; a bounds request or quit behind a frame is served
    /// after it, never in its place (the front end waits for that frame's reply).
    #[test]
    fn draining_keeps_the_newest_frame_and_what_follows_it() {
        let (tx, rx) = std::sync::mpsc::channel();
        let state = crate::state::tests::state();
        tx.send(frame(1)).unwrap();
        tx.send(frame(2)).unwrap();
        tx.send(Msg::VisibleBounds { state }).unwrap();
        tx.send(frame(3)).unwrap();
        let mut pending = None;
        assert_eq!(id(&next_request(&rx, &mut pending)), Some(2));
        assert!(matches!(
            next_request(&rx, &mut pending),
            Msg::VisibleBounds { .. }
        ));
        assert_eq!(id(&next_request(&rx, &mut pending)), Some(3));
        // A hang-up behind a frame: the frame first, then quit.
        tx.send(frame(4)).unwrap();
        drop(tx);
        assert_eq!(id(&next_request(&rx, &mut pending)), Some(4));
        assert!(matches!(next_request(&rx, &mut pending), Msg::Quit));
        assert!(matches!(next_request(&rx, &mut pending), Msg::Quit));
    }
}
