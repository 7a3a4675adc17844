//! The device frame ending in fragment lists, for the MPI compositor: traversal, march and the
//! per-pixel depth merge on the device in one submission, and one download of the lists in the
//! exchange layout ([`PixelLists`]: per pixel, sorted by depth then cluster id, pixels in order,
//! so each destination rank's pixel range is contiguous).

use super::{DeviceFrameReport, GpuFrameError, GpuScene};
use crate::camera::Camera;
use crate::frame::{FrameDiag, FrameStats};
use crate::prepare::PreparedCluster;
use shellmarch_composite::{Fragment, PixelLists};
use shellmarch_gpu::frame::ListFragment;
use shellmarch_march::MarchParams;
use std::time::Instant;

// The device writes shellmarch_composite::Fragment's layout.
const _: () = {
    assert!(core::mem::size_of::<ListFragment>() == core::mem::size_of::<Fragment>());
    assert!(core::mem::offset_of!(ListFragment, depth) == core::mem::offset_of!(Fragment, depth));
    assert!(core::mem::offset_of!(ListFragment, rgba) == core::mem::offset_of!(Fragment, rgba));
    assert!(
        core::mem::offset_of!(ListFragment, cluster) == core::mem::offset_of!(Fragment, cluster)
    );
};

/// A device frame's fragment lists and what the report needs of it.
pub struct DeviceLists {
    /// This rank's lists, in the MPI compositor's exchange layout.
    pub lists: PixelLists,
    /// Per pixel march steps.
    pub diag: FrameDiag,
    /// The frame's counters.
    pub stats: FrameStats,
    /// GPU time per stage, ms.
    pub stages_ms: Vec<(String, f64)>,
    /// Submissions, wall and host times.
    pub report: DeviceFrameReport,
}

impl GpuScene {
    /// Renders this rank's clusters on the device in one submission ending in fragment lists
    /// for the MPI compositor (`fragments = "all"`; see [`GpuScene::device_frame_blocker`] for
    /// what else it needs). The lists equal the per-stage path's ([`GpuScene::render_fragments`]
    /// with [`shellmarch_composite::FragmentPolicy::All`]) bit for bit: the same march, and the
    /// merge order of the fragment store.
    pub fn render_lists(
        &self,
        prepared: &[PreparedCluster],
        cam: &Camera,
        prm: &MarchParams,
    ) -> Result<DeviceLists, GpuFrameError> {
        let (w, h) = (cam.width, cam.height);
        let t0 = Instant::now();
        let (mut out, frame_buffer_bytes) = self.run_device_frame(prepared, cam, prm, true)?;
        let t_host = Instant::now();
        let dl = out.lists.take().ok_or(GpuFrameError::NoLists)?;
        let lists = {
            use rayon::prelude::*;
            PixelLists {
                width: w,
                height: h,
                offsets: dl.offsets,
                frags: dl
                    .fragments
                    .par_iter()
                    .map(|f| Fragment::new(f.depth, f.rgba, f.cluster))
                    .collect(),
                overflowed: 0,
            }
        };
        lists.validate().map_err(GpuFrameError::Lists)?;
        let steps: Vec<u32> = {
            use rayon::prelude::*;
            out.pixels.par_iter().map(|p| p.steps).collect()
        };
        let host_image_s = t_host.elapsed().as_secs_f64();
        let (stats, report) = super::frame_accounts(&out, t0, frame_buffer_bytes, host_image_s);
        Ok(DeviceLists {
            lists,
            diag: FrameDiag { steps },
            stats,
            stages_ms: out.stages_ms,
            report,
        })
    }
}
