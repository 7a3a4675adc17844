//! Pinhole camera: pixel (i, j), i to the right and j downward from the top-left corner, has its
//! ray through the pixel centre, starting at the eye.

use crate::scene::CameraSection;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    pub eye: [f64; 3],
    pub target: [f64; 3],
    pub up: [f64; 3],
    pub fovy_deg: f64,
    pub width: u32,
    pub height: u32,
}

pub(crate) fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
pub(crate) fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
fn norm(a: [f64; 3]) -> [f64; 3] {
    let l = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    [a[0] / l, a[1] / l, a[2] / l]
}

impl Camera {
    pub fn from_section(c: &CameraSection) -> Camera {
        Camera {
            eye: c.eye,
            target: c.target,
            up: c.up,
            fovy_deg: c.fovy_deg,
            width: c.width,
            height: c.height,
        }
    }

    /// A camera that frames bounds `b` from the direction (1, −1.5, 0.75), z up.
    pub fn framing(b: &[f64; 6], width: u32, height: u32) -> Camera {
        let c = [
            0.5 * (b[0] + b[3]),
            0.5 * (b[1] + b[4]),
            0.5 * (b[2] + b[5]),
        ];
        let r =
            0.5 * ((b[3] - b[0]).powi(2) + (b[4] - b[1]).powi(2) + (b[5] - b[2]).powi(2)).sqrt();
        let fovy: f64 = 35.0;
        let aspect = width as f64 / height as f64;
        let half = (fovy.to_radians() * 0.5)
            .tan()
            .min((fovy.to_radians() * 0.5).tan() * aspect);
        let dist = r.max(1e-300) / half.atan().sin() * 1.05;
        let dir = norm([1.0, -1.5, 0.75]);
        Camera {
            eye: [
                c[0] + dist * dir[0],
                c[1] + dist * dir[1],
                c[2] + dist * dir[2],
            ],
            target: c,
            up: [0.0, 0.0, 1.0],
            fovy_deg: fovy,
            width,
            height,
        }
    }

    /// The camera rotated by `deg` degrees about the up axis through the target.
    pub fn orbit(&self, deg: f64) -> Camera {
        let up = norm(self.up);
        let v = sub(self.eye, self.target);
        let (s, c) = deg.to_radians().sin_cos();
        // Rodrigues' rotation of v about up.
        let k_x_v = cross(up, v);
        let k_d_v = up[0] * v[0] + up[1] * v[1] + up[2] * v[2];
        let r = [
            v[0] * c + k_x_v[0] * s + up[0] * k_d_v * (1.0 - c),
            v[1] * c + k_x_v[1] * s + up[1] * k_d_v * (1.0 - c),
            v[2] * c + k_x_v[2] * s + up[2] * k_d_v * (1.0 - c),
        ];
        Camera {
            eye: [
                self.target[0] + r[0],
                self.target[1] + r[1],
                self.target[2] + r[2],
            ],
            ..*self
        }
    }

    /// Per-frame basis: (forward, right, true up) scaled for pixel offsets.
    pub fn basis(&self) -> RayGen {
        let f = norm(sub(self.target, self.eye));
        let r = norm(cross(f, self.up));
        let u = cross(r, f);
        let th = (self.fovy_deg.to_radians() * 0.5).tan();
        let aspect = self.width as f64 / self.height as f64;
        RayGen {
            eye: self.eye,
            f,
            r: [r[0] * th * aspect, r[1] * th * aspect, r[2] * th * aspect],
            u: [u[0] * th, u[1] * th, u[2] * th],
            w: self.width,
            h: self.height,
        }
    }
}

impl RayGen {
    /// The pixels whose rays can meet the box `b` (`[xmin, ymin, zmin, xmax, ymax, zmax]`): the
    /// rectangle `[x0, y0, width, height]` around the projections of its corners, widened by
    /// `margin` pixels; `[0, 0, 0, 0]` when it lies off the image; `None` when a corner is not in
    /// front of the eye (then every pixel may see it).
    pub fn pixel_rect(&self, b: &[f64; 6], margin: f64) -> Option<[u32; 4]> {
        let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for k in 0..8 {
            let p = [
                b[if k & 1 == 0 { 0 } else { 3 }],
                b[if k & 2 == 0 { 1 } else { 4 }],
                b[if k & 4 == 0 { 2 } else { 5 }],
            ];
            let ([i, j], z, dist) = self.project(p);
            if !(z > 1e-9 * dist) {
                return None;
            }
            x0 = x0.min(i);
            x1 = x1.max(i);
            y0 = y0.min(j);
            y1 = y1.max(j);
        }
        let (w, h) = (self.w as f64, self.h as f64);
        let lo_x = (x0 - margin).floor().max(0.0);
        let hi_x = (x1 + margin).ceil().min(w - 1.0);
        let lo_y = (y0 - margin).floor().max(0.0);
        let hi_y = (y1 + margin).ceil().min(h - 1.0);
        if !(lo_x <= hi_x && lo_y <= hi_y) {
            return Some([0, 0, 0, 0]);
        }
        Some([
            lo_x as u32,
            lo_y as u32,
            (hi_x - lo_x) as u32 + 1,
            (hi_y - lo_y) as u32 + 1,
        ])
    }
}

impl RayGen {
    /// Where point `p` projects: its pixel coordinates (i, j) in the rule of [`RayGen::dir`]
    /// (pixel centres at whole numbers; meaningful where the depth is positive), its depth along
    /// the view direction and its distance from the eye.
    #[inline]
    pub fn project(&self, p: [f64; 3]) -> ([f64; 2], f64, f64) {
        self.project_rel(sub(p, self.eye))
    }

    /// [`RayGen::project`] of the point `eye + v`.
    #[inline]
    pub fn project_rel(&self, v: [f64; 3]) -> ([f64; 2], f64, f64) {
        let dot = |a: [f64; 3], c: [f64; 3]| a[0] * c[0] + a[1] * c[1] + a[2] * c[2];
        let z = dot(v, self.f);
        // P = s (f + x r + y u) with f, r, u orthogonal: x = (v·r) / (|r|² z).
        let x = dot(v, self.r) / (dot(self.r, self.r) * z);
        let y = dot(v, self.u) / (dot(self.u, self.u) * z);
        // Pixel rule of `dir`: x = 2 (i + 0.5) / w − 1, y = 1 − 2 (j + 0.5) / h.
        let i = (x + 1.0) * 0.5 * self.w as f64 - 0.5;
        let j = (1.0 - y) * 0.5 * self.h as f64 - 0.5;
        ([i, j], z, dot(v, v).sqrt())
    }

    /// A lower bound of the cosine between any pixel centre's ray and the forward axis (of
    /// `z / |v|` for a point `v` on such a ray): 1 / √(1 + |r|² + |u|²), the image's corner.
    pub fn min_cos(&self) -> f64 {
        let dot = |a: [f64; 3]| a[0] * a[0] + a[1] * a[1] + a[2] * a[2];
        1.0 / (dot(self.f) + dot(self.r) + dot(self.u)).sqrt()
    }

    /// Image width and height in pixels.
    pub fn size(&self) -> (u32, u32) {
        (self.w, self.h)
    }
}

/// Generates the primary rays of a frame.
#[derive(Clone, Copy, Debug)]
pub struct RayGen {
    pub eye: [f64; 3],
    f: [f64; 3],
    r: [f64; 3],
    u: [f64; 3],
    w: u32,
    h: u32,
}

impl RayGen {
    /// The same pinhole for the GPU, whose shaders generate the rays (`pixel_dir`): this basis
    /// rounded to f32, the pixel rule of [`RayGen::dir`] evaluated in f32.
    pub fn gpu_rays(&self) -> shellmarch_gpu::rays::Rays {
        shellmarch_gpu::rays::Rays::pinhole(self.eye, self.w, self.h, self.f, self.r, self.u)
    }

    /// Unit direction of pixel (i, j).
    pub fn dir(&self, i: u32, j: u32) -> [f64; 3] {
        let x = 2.0 * (i as f64 + 0.5) / self.w as f64 - 1.0;
        let y = 1.0 - 2.0 * (j as f64 + 0.5) / self.h as f64;
        norm([
            self.f[0] + x * self.r[0] + y * self.u[0],
            self.f[1] + x * self.r[1] + y * self.u[1],
            self.f[2] + x * self.r[2] + y * self.u[2],
        ])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn centre_pixel_looks_at_the_target_and_top_row_looks_up() {
        let c = Camera {
            eye: [0.0, -5.0, 0.0],
            target: [0.0; 3],
            up: [0.0, 0.0, 1.0],
            fovy_deg: 90.0,
            width: 3,
            height: 3,
        };
        let g = c.basis();
        let d = g.dir(1, 1);
        assert!((d[1] - 1.0).abs() < 1e-15);
        // fovy 90°: the top row's centre is at y = 1 − 1/3 of the half-height, tan = 2/3.
        let t = g.dir(1, 0);
        assert!((t[2] / t[1] - 2.0 / 3.0).abs() < 1e-14, "{t:?}");
        let r = g.dir(2, 1);
        assert!(r[0] > 0.0, "i grows to the right");
    }

    #[test]
    fn framing_sees_every_corner() {
        let b = [-1.0, -2.0, 0.0, 3.0, 1.0, 0.5];
        let c = Camera::framing(&b, 64, 48);
        let f = norm(sub(c.target, c.eye));
        let th = (c.fovy_deg.to_radians() * 0.5).tan();
        for k in 0..8 {
            let p = [
                b[if k & 1 == 0 { 0 } else { 3 }],
                b[if k & 2 == 0 { 1 } else { 4 }],
                b[if k & 4 == 0 { 2 } else { 5 }],
            ];
            let v = sub(p, c.eye);
            let z = v[0] * f[0] + v[1] * f[1] + v[2] * f[2];
            let right = norm(cross(f, c.up));
            let up = cross(right, f);
            let y = (v[0] * up[0] + v[1] * up[1] + v[2] * up[2]) / z;
            let x = (v[0] * right[0] + v[1] * right[1] + v[2] * right[2]) / z;
            assert!(
                z > 0.0 && y.abs() < th,
                "corner {k} outside the view vertically"
            );
            assert!(
                x.abs() < th * 64.0 / 48.0,
                "corner {k} outside the view horizontally"
            );
        }
    }
}
