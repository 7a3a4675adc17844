//! The primary rays of a frame, generated in the shaders: one eye and a pinhole basis instead of
//! one uploaded direction per pixel.
//!
//! - **Rule**: pixel (i, j) of a `width × height` image has the unit direction
//!   `normalize(forward + (2i + 1 − width) · right_step + (height − 2j − 1) · up_step)`, the pixel
//!   rule of `shellmarch_render`'s `RayGen::dir` (x = 2 (i + ½) / w − 1, y = 1 − 2 (j + ½) / h)
//!   with the divisions by the image size folded into the steps (`right / width`,
//!   `up / height`, computed in f64 on the host, then rounded to f32).
//! - **One function**: `pixel_dir` in `shaders/shared.wgsl`, used by the three traversal
//!   shaders and the marcher, so traversal and marching see the same f32 direction for a pixel;
//!   [`RayCamera::dir`] is its host twin, bit for bit wherever the device rounds `+`, `·`, `/`
//!   and `sqrt` correctly (lavapipe): the f32 emulations that serve as oracles
//!   ([`crate::walk_emu`]) take their directions from it.
//! - **No fused multiply-adds**: the shader XORs every product with [`RayCamera::zero`] (always
//!   0, unknown to the compiler) before adding it, so no compiler contracts the sums into FMAs,
//!   and the same sequence of roundings happens in every shader; the square root is passed
//!   through the same barrier so that `d / sqrt(l²)` is not rewritten as `d · rsqrt(l²)`.
//! - **Eye**: per cluster, relative to the cluster's origin, computed in f64 on the host (the
//!   traversal's and the marcher's push constants); [`Rays::eye`] is the world position.
//! - **Cost**: the f32 rule rounds the three products, two sums per component, the squared
//!   length, the root and the division: a direction within a few f32 ulps of the f64 rule
//!   (`crates/gpu/src/rays.rs`'s tests bound it), where uploading the f64 rule rounded to f32
//!   was within half an ulp. Rays move by ~1e-6 of the distances involved at most, inside the
//!   traversal's box padding and the GPU tests' tolerances.

use bytemuck::{Pod, Zeroable};

/// The shaders' ray source (WGSL `RayCamera` in `shaders/shared.wgsl`, 48 bytes), bound as a
/// one-element storage buffer where the per-pixel directions were.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct RayCamera {
    /// Direction of the image centre (not necessarily unit).
    pub forward: [f32; 3],
    /// Image width.
    pub width: u32,
    /// The right vector over the width: pixel i adds `2i + 1 − width` of it.
    pub right_step: [f32; 3],
    /// Image height.
    pub height: u32,
    /// The up vector over the height: pixel j adds `height − 2j − 1` of it.
    pub up_step: [f32; 3],
    /// Always 0 (XORed into the products so that no compiler fuses them into FMAs).
    pub zero: u32,
}
/// Bytes of [`RayCamera`].
pub const RAY_CAMERA_BYTES: usize = 48;
const _: () = assert!(core::mem::size_of::<RayCamera>() == RAY_CAMERA_BYTES);

impl RayCamera {
    /// The unit f32 direction of pixel (i, j): `pixel_dir` of `shaders/shared.wgsl`, operation
    /// for operation (Rust never contracts `a * b + c`).
    pub fn dir(&self, i: u32, j: u32) -> [f32; 3] {
        let a = (2 * i as i64 + 1 - self.width as i64) as f32;
        let b = (self.height as i64 - 2 * j as i64 - 1) as f32;
        let d: [f32; 3] =
            std::array::from_fn(|k| self.forward[k] + a * self.right_step[k] + b * self.up_step[k]);
        let l2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
        let l = l2.sqrt();
        [d[0] / l, d[1] / l, d[2] / l]
    }

    /// [`RayCamera::dir`] of pixel index `y · width + x`.
    pub fn dir_at(&self, pixel: u32) -> [f32; 3] {
        let w = self.width.max(1);
        self.dir(pixel % w, pixel / w)
    }
}

/// The primary rays of a frame: the eye (f64, world) and the f32 pinhole rule of every pixel.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rays {
    /// World position of the eye (f64).
    pub eye: [f64; 3],
    /// Image width.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// The rule the shaders evaluate.
    pub camera: RayCamera,
}

impl Rays {
    /// A pinhole: pixel (i, j) looks along `forward + x · right + y · up` with
    /// x = 2 (i + ½) / width − 1 and y = 1 − 2 (j + ½) / height (`RayGen::dir`'s vectors: `right`
    /// and `up` scaled to the half-extent of the image plane at distance |forward|).
    pub fn pinhole(
        eye: [f64; 3],
        width: u32,
        height: u32,
        forward: [f64; 3],
        right: [f64; 3],
        up: [f64; 3],
    ) -> Rays {
        let (w, h) = (width.max(1) as f64, height.max(1) as f64);
        Rays {
            eye,
            width,
            height,
            camera: RayCamera {
                forward: forward.map(|x| x as f32),
                width,
                right_step: right.map(|x| (x / w) as f32),
                height,
                up_step: up.map(|x| (x / h) as f32),
                zero: 0,
            },
        }
    }

    /// One ray from `eye` along `dir` (a 1 × 1 image; its direction is `dir` rounded to f32 and
    /// normalised in f32).
    pub fn single(eye: [f64; 3], dir: [f64; 3]) -> Rays {
        Rays::pinhole(eye, 1, 1, dir, [0.0; 3], [0.0; 3])
    }

    /// The f32 unit direction of pixel (i, j), as the shaders compute it.
    pub fn dir(&self, i: u32, j: u32) -> [f32; 3] {
        self.camera.dir(i, j)
    }

    /// [`Rays::dir`] of pixel index `y · width + x`.
    pub fn dir_at(&self, pixel: u32) -> [f32; 3] {
        self.camera.dir_at(pixel)
    }

    /// Number of rays.
    pub fn len(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// Whether there are no rays.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn norm(a: [f64; 3]) -> [f64; 3] {
        let l = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
        a.map(|x| x / l)
    }

    /// The f32 rule against the f64 pinhole rule (written out here as `RayGen::dir` has it):
    /// every component within 4 f32 ulps of 1 (4.8e-7), and the mean far below. Bound: the
    /// rule's roundings (product ½ ulp, two sums ½ ulp each of the sum, squared length and root
    /// ½ ulp each of a quantity near 1, division ½ ulp) sum to under 3 ulps of |d| ≤ ~1.3 here.
    #[test]
    fn f32_rule_is_within_a_few_ulps_of_the_f64_rule() {
        let (w, h) = (1024u32, 768u32);
        // The demo-like camera: eye [-14, -16, 8] towards [1, 0, 0], fovy 40°.
        let eye = [-14.0, -16.0, 8.0];
        let f = norm([15.0, 16.0, -8.0]);
        let r = norm([f[1], -f[0], 0.0]);
        let u = [
            r[1] * f[2] - r[2] * f[1],
            r[2] * f[0] - r[0] * f[2],
            r[0] * f[1] - r[1] * f[0],
        ];
        let th = (20f64).to_radians().tan();
        let aspect = w as f64 / h as f64;
        let rs = r.map(|x| x * th * aspect);
        let us = u.map(|x| x * th);
        let rays = Rays::pinhole(eye, w, h, f, rs, us);
        let (mut worst, mut sum, mut n) = (0f64, 0f64, 0u64);
        for j in (0..h).step_by(7) {
            for i in (0..w).step_by(5) {
                let x = 2.0 * (i as f64 + 0.5) / w as f64 - 1.0;
                let y = 1.0 - 2.0 * (j as f64 + 0.5) / h as f64;
                let want = norm(std::array::from_fn(|k| f[k] + x * rs[k] + y * us[k]));
                let got = rays.dir(i, j);
                for k in 0..3 {
                    let e = (got[k] as f64 - want[k]).abs();
                    worst = worst.max(e);
                    sum += e;
                    n += 1;
                }
                let l: f64 = got.iter().map(|&c| (c as f64) * (c as f64)).sum();
                assert!(
                    (l.sqrt() - 1.0).abs() < 4.0 * f32::EPSILON as f64,
                    "unit: {l}"
                );
            }
        }
        assert!(worst <= 4.0 * f32::EPSILON as f64, "worst {worst:e}");
        assert!(
            sum / (n as f64) < 1.0 * f32::EPSILON as f64,
            "mean {:e}",
            sum / n as f64
        );
        eprintln!(
            "f32 pixel rule vs f64: worst {worst:.2e}, mean {:.2e}",
            sum / n as f64
        );
    }

    #[test]
    fn centre_pixel_of_an_odd_image_looks_along_forward() {
        let rays = Rays::pinhole(
            [0.0; 3],
            5,
            3,
            [0.0, 0.0, 2.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
        );
        assert_eq!(rays.dir(2, 1), [0.0, 0.0, 1.0]);
        // Left of centre looks to −x, the top row to +y.
        assert!(rays.dir(0, 1)[0] < 0.0 && rays.dir(2, 0)[1] > 0.0);
        assert_eq!(rays.dir_at(5 + 2), rays.dir(2, 1));
        let one = Rays::single([1.0; 3], [0.0, 3.0, 4.0]);
        assert_eq!(one.dir(0, 0), [0.0, 0.6, 0.8]);
    }
}
