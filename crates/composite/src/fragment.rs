//! The fragment record, its wire encodings, the `over` operator and the merge order.

use std::cmp::Ordering;

/// One ray segment's integrated colour.
///
/// `rgba` is **premultiplied**, linear; `depth` is the ray parameter `t` of the segment's entry;
/// `cluster` is the id of the cluster that produced the segment (it breaks depth ties, so the
/// result does not depend on which rank a cluster lives on).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Fragment {
    /// Ray parameter `t` of the segment's entry face.
    pub depth: f32,
    /// Premultiplied linear colour and opacity of the integrated segment.
    pub rgba: [f32; 4],
    /// Cluster id; second key of the depth order.
    pub cluster: u32,
}

const _: () = assert!(std::mem::size_of::<Fragment>() == 24);
const _: () = assert!(std::mem::align_of::<Fragment>() == 4);

impl Fragment {
    /// A fragment at `depth` with colour `rgba` (premultiplied) from `cluster`.
    pub const fn new(depth: f32, rgba: [f32; 4], cluster: u32) -> Self {
        Self {
            depth,
            rgba,
            cluster,
        }
    }
}

/// Premultiplied front-to-back *over*: `front + (1 − front.a) · back`, per channel.
///
/// Written as a separate multiply and add (never fused) so that every build gives the same bits.
#[inline]
pub fn over(front: [f32; 4], back: [f32; 4]) -> [f32; 4] {
    let t = 1.0 - front[3];
    [
        front[0] + t * back[0],
        front[1] + t * back[1],
        front[2] + t * back[2],
        front[3] + t * back[3],
    ]
}

/// Maps an `f32` to a `u32` whose unsigned order is [`f32::total_cmp`]'s order
/// (−NaN < −∞ < … < −0 < +0 < … < +∞ < +NaN).
#[inline]
pub(crate) fn depth_key(d: f32) -> u32 {
    let b = d.to_bits();
    if b & 0x8000_0000 != 0 {
        !b
    } else {
        b | 0x8000_0000
    }
}

/// The order of fragments within one list: depth ([`f32::total_cmp`]), then cluster id.
/// Lists are sorted stably with it, so equal keys keep their arrival order.
#[inline]
pub(crate) fn list_order(a: &Fragment, b: &Fragment) -> Ordering {
    a.depth
        .total_cmp(&b.depth)
        .then_with(|| a.cluster.cmp(&b.cluster))
}

/// How fragments travel between ranks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
#[non_exhaustive]
pub enum Encoding {
    /// The whole [`Fragment`], 24 bytes: f32 depth, 4 × f32 premultiplied RGBA, u32 cluster.
    #[default]
    Full,
    /// 8 bytes: f32 depth, then R, G, B, A as 8-bit fixed point (`round(clamp(c, 0, 1) · 255)`).
    ///
    /// The cluster id is dropped: received fragments carry cluster 0, so fragments of equal depth
    /// from different ranks are ordered by source rank (arrival order) instead of cluster id.
    /// Within one rank the order is the sender's list order (depth, cluster), which is kept.
    Compact8,
}

impl Encoding {
    /// Bytes per fragment on the wire.
    pub const fn bytes_per_fragment(self) -> usize {
        match self {
            Encoding::Full => 24,
            Encoding::Compact8 => 8,
        }
    }

    /// Dump-file code of the encoding.
    pub(crate) const fn code(self) -> u32 {
        match self {
            Encoding::Full => 0,
            Encoding::Compact8 => 1,
        }
    }

    pub(crate) fn from_code(c: u32) -> Option<Self> {
        match c {
            0 => Some(Encoding::Full),
            1 => Some(Encoding::Compact8),
            _ => None,
        }
    }

    /// Appends the encoded `frags` to `out` (little-endian).
    pub(crate) fn encode_into(self, frags: &[Fragment], out: &mut Vec<u8>) {
        match self {
            Encoding::Full => {
                for f in frags {
                    out.extend_from_slice(&f.depth.to_le_bytes());
                    for c in f.rgba {
                        out.extend_from_slice(&c.to_le_bytes());
                    }
                    out.extend_from_slice(&f.cluster.to_le_bytes());
                }
            }
            Encoding::Compact8 => {
                for f in frags {
                    out.extend_from_slice(&f.depth.to_le_bytes());
                    out.extend(f.rgba.map(quantize8));
                }
            }
        }
    }

    /// Decodes `bytes` (a whole number of encoded fragments) into `out`.
    pub(crate) fn decode_into(self, bytes: &[u8], out: &mut [Fragment]) {
        let n = self.bytes_per_fragment();
        debug_assert_eq!(bytes.len(), out.len() * n);
        let f32_at = |b: &[u8], i: usize| f32::from_le_bytes(b[i..i + 4].try_into().unwrap());
        match self {
            Encoding::Full => {
                for (o, b) in out.iter_mut().zip(bytes.chunks_exact(n)) {
                    *o = Fragment {
                        depth: f32_at(b, 0),
                        rgba: [f32_at(b, 4), f32_at(b, 8), f32_at(b, 12), f32_at(b, 16)],
                        cluster: u32::from_le_bytes(b[20..24].try_into().unwrap()),
                    };
                }
            }
            Encoding::Compact8 => {
                for (o, b) in out.iter_mut().zip(bytes.chunks_exact(n)) {
                    *o = Fragment {
                        depth: f32_at(b, 0),
                        rgba: [b[4], b[5], b[6], b[7]].map(dequantize8),
                        cluster: 0,
                    };
                }
            }
        }
    }

    /// What a fragment looks like after a round trip through this encoding.
    pub fn round_trip(self, f: Fragment) -> Fragment {
        match self {
            Encoding::Full => f,
            Encoding::Compact8 => Fragment {
                depth: f.depth,
                rgba: f.rgba.map(|c| dequantize8(quantize8(c))),
                cluster: 0,
            },
        }
    }
}

#[inline]
fn quantize8(c: f32) -> u8 {
    // NaN clamps to NaN, and `as` maps NaN to 0.
    (c.clamp(0.0, 1.0) * 255.0 + 0.5) as u8
}

#[inline]
fn dequantize8(q: u8) -> f32 {
    q as f32 * (1.0 / 255.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn depth_key_matches_total_cmp() {
        let v = [
            f32::NEG_INFINITY,
            -1.5,
            -0.0,
            0.0,
            1e-40,
            1.0,
            2.5,
            f32::INFINITY,
            f32::NAN,
        ];
        for a in v {
            for b in v {
                assert_eq!(depth_key(a).cmp(&depth_key(b)), a.total_cmp(&b), "{a} {b}");
            }
        }
    }

    #[test]
    fn encodings_round_trip() {
        let f = Fragment::new(3.25, [0.1, 0.2, 0.3, 0.5], 77);
        for e in [Encoding::Full, Encoding::Compact8] {
            let mut b = Vec::new();
            e.encode_into(&[f, f], &mut b);
            assert_eq!(b.len(), 2 * e.bytes_per_fragment());
            let mut out = [Fragment::new(0.0, [0.0; 4], 0); 2];
            e.decode_into(&b, &mut out);
            assert_eq!(out[0], e.round_trip(f));
            assert_eq!(out[1], e.round_trip(f));
        }
        let c = Encoding::Compact8.round_trip(f);
        assert_eq!(c.cluster, 0);
        assert_eq!(c.depth, 3.25);
        for (a, b) in c.rgba.iter().zip(f.rgba) {
            assert!((a - b).abs() <= 0.5 / 255.0 + 1e-7);
        }
        // Out-of-range and NaN channels clamp.
        let g = Encoding::Compact8.round_trip(Fragment::new(0.0, [-1.0, 2.0, f32::NAN, 1.0], 0));
        assert_eq!(g.rgba, [0.0, 1.0, 0.0, 1.0]);
    }
}
