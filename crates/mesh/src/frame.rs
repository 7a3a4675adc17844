//! Positions for the GPU: f32 relative to an origin, identical for a seam vertex in every cluster.

/// The frame in which a cluster's positions go to a GPU.
///
/// All clusters of one mesh share `quantum_exp`, derived from the whole mesh's extent (under MPI,
/// agreed by an Allreduce of the extent). Positions are first snapped in f64 to the absolute grid
/// 2^(quantum_exp − 24), then taken relative to an origin that is a multiple of 2^quantum_exp.
/// Every snapped position within 2^quantum_exp of the origin is then exactly representable in f32,
/// so `origin + f32(p − origin)` is the same point whichever cluster (origin) it went through.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GpuFrame {
    pub origin: [f64; 3],
    pub quantum_exp: i32,
}

impl GpuFrame {
    /// `quantum_exp` for a mesh whose largest bounding-box side is `extent`: the f32 mantissa then
    /// resolves extent / 2^23, about 1e-7 of the mesh size.
    pub fn quantum_exp_for_extent(extent: f64) -> i32 {
        let e = extent.abs().max(f64::MIN_POSITIVE);
        e.log2().ceil() as i32 + 1
    }

    /// The frame for one cluster with bounds `b` in a mesh with the given `quantum_exp`.
    pub fn for_cluster(b: &[f64; 6], quantum_exp: i32) -> GpuFrame {
        let g = 2f64.powi(quantum_exp);
        let mut origin = [0.0; 3];
        for k in 0..3 {
            let c = 0.5 * (b[k] + b[k + 3]);
            origin[k] = (c / g).round() * g;
        }
        GpuFrame {
            origin,
            quantum_exp,
        }
    }

    /// Snap to the shared absolute grid (independent of the origin).
    pub fn snap(&self, p: [f64; 3]) -> [f64; 3] {
        let q = 2f64.powi(self.quantum_exp - 24);
        [
            (p[0] / q).round() * q,
            (p[1] / q).round() * q,
            (p[2] / q).round() * q,
        ]
    }

    /// f32 position relative to the origin.
    pub fn to_gpu(&self, p: [f64; 3]) -> [f32; 3] {
        let s = self.snap(p);
        [
            (s[0] - self.origin[0]) as f32,
            (s[1] - self.origin[1]) as f32,
            (s[2] - self.origin[2]) as f32,
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seam_vertex_is_identical_through_two_origins_far_from_zero() {
        // Mesh spans x in 1e5+2 .. 1e5+5; two clusters meet at x = 1e5+3.5 and round to
        // different origins (multiples of 8).
        let qe = GpuFrame::quantum_exp_for_extent(3.0);
        let a = GpuFrame::for_cluster(&[1e5 + 2.0, 1e5, 1e5, 1e5 + 3.5, 1e5 + 1.0, 1e5 + 1.0], qe);
        let b = GpuFrame::for_cluster(&[1e5 + 3.5, 1e5, 1e5, 1e5 + 5.0, 1e5 + 1.0, 1e5 + 1.0], qe);
        assert_ne!(a.origin, b.origin);
        for i in 0..1000 {
            let p = [
                1e5 + 3.5 + (i as f64) * 1.1e-9,
                1e5 + (i as f64) * 0.000_937_1,
                1e5 + 0.3 + (i as f64) * 1.3e-7,
            ];
            let pa = a.to_gpu(p);
            let pb = b.to_gpu(p);
            for k in 0..3 {
                let wa = a.origin[k] + pa[k] as f64;
                let wb = b.origin[k] + pb[k] as f64;
                assert_eq!(wa, wb, "vertex {i} axis {k}");
                assert!(
                    (wa - p[k]).abs() <= 2f64.powi(qe - 24),
                    "snap error too large"
                );
            }
        }
    }
}
