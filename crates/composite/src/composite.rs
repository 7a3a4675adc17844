//! Deep (direct-send) and IceT-style compositing, over a [`Comm`] or over virtual ranks.

use std::borrow::Cow;
use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::ops::Range;
use std::time::Instant;

use rayon::prelude::*;

use crate::comm::Comm;
use crate::counters::{counter_bits, pack_counts, packed_len, unpack_counts};
use crate::fragment::{depth_key, over, Encoding, Fragment};
use crate::store::PixelLists;

/// Which compositor runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum Mode {
    /// Deep compositing (paper III-D): all ranks' fragments of a pixel merged in depth order.
    #[default]
    Deep,
    /// The single-fragment baseline: every rank first collapses each pixel's list to one fragment
    /// (front-to-back `over` in its own order, depth and cluster of its nearest fragment), then
    /// the ranks are blended nearest `icet_key` first (ties by rank), as IceT does. Wrong where
    /// clusters of different ranks interleave along a ray.
    Icet,
}

/// How a destination rank merges the `R` sorted lists of a pixel. All choices give the same
/// bits; only the speed differs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum Merge {
    /// [`Merge::Scan`] where at most [`SCAN_MAX_LISTS`] lists of the pixel are non-empty,
    /// [`Merge::Heap`] above.
    #[default]
    Auto,
    /// Scan all list heads for the nearest fragment, `Θ(F·R)` per pixel (what the paper does).
    Scan,
    /// A binary heap of list heads, `Θ(F·log R)` per pixel.
    Heap,
}

/// [`Merge::Auto`] scans list heads up to this many non-empty lists per pixel and uses a heap
/// above. Chosen from `benches/composite.rs` on a 2-core machine (see the crate doc).
pub const SCAN_MAX_LISTS: usize = 16;

/// Everything [`composite_with`] can be told.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub struct CompositeParams {
    /// Deep or IceT-style.
    pub mode: Mode,
    /// Fragment encoding on the wire.
    pub encoding: Encoding,
    /// Merge algorithm at the destination.
    pub merge: Merge,
}

impl CompositeParams {
    /// Deep compositing, full-precision fragments, automatic merge.
    pub const fn deep() -> Self {
        Self {
            mode: Mode::Deep,
            encoding: Encoding::Full,
            merge: Merge::Auto,
        }
    }
    /// The IceT-style baseline, full precision.
    pub const fn icet() -> Self {
        Self {
            mode: Mode::Icet,
            encoding: Encoding::Full,
            merge: Merge::Auto,
        }
    }
}

/// The composited frame (on rank 0).
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    /// Frame width.
    pub width: u32,
    /// Frame height.
    pub height: u32,
    /// Premultiplied linear RGBA per pixel, row-major; zero where no fragment.
    pub rgba: Vec<[f32; 4]>,
    /// Depth of the nearest composited fragment, `+∞` where none.
    pub depth: Vec<f32>,
    /// Fragments composited per pixel, all ranks together (in [`Mode::Icet`]: the ranks'
    /// collapsed fragments, so at most one per rank).
    pub fragments: Vec<u32>,
}

/// What one call cost. In [`composite_virtual_with`] the byte and fragment figures are summed
/// over the virtual ranks.
#[derive(Clone, Debug, Default, PartialEq)]
#[non_exhaustive]
pub struct CompositeStats {
    /// Bytes this rank handed to other ranks in all collectives (its own block excluded).
    pub bytes_sent: u64,
    /// Bytes this rank received from other ranks (its own block excluded).
    pub bytes_received: u64,
    /// Copies into or out of host staging buffers made by the compositor: counter packing and
    /// unpacking, Compact8 encoding and decoding, unpacking the gathered frame. Full-precision
    /// fragments are sent straight from [`PixelLists::frags`] and received straight into the
    /// merge buffer, so they add none here (MPI's own copies are not seen).
    pub host_copies: u64,
    /// Bytes moved by those copies.
    pub host_copy_bytes: u64,
    /// Width of the exchanged per-pixel counters: 2, 4, 8 or 32.
    pub counter_bits: u32,
    /// Longest per-pixel list on any rank (after the IceT collapse in [`Mode::Icet`]).
    pub max_list: u32,
    /// Fragments sent to other ranks.
    pub fragments_sent: u64,
    /// Fragments received from other ranks.
    pub fragments_received: u64,
    /// Fragments composited in this rank's pixel range (own ones included).
    pub fragments_composited: u64,
    /// Wall time of the whole call.
    pub seconds: f64,
    /// Of which in the counter and fragment exchanges (including packing and decoding).
    pub seconds_exchange: f64,
    /// Of which merging and compositing the pixel range.
    pub seconds_merge: f64,
}

/// Why compositing failed. In [`composite`] every rank returns the same error (the checks are
/// agreed on collectively) unless noted.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CompositeError {
    /// Ranks passed lists of different frame sizes.
    #[error("ranks disagree on the frame size: widths {min_width}..={max_width}, heights {min_height}..={max_height}")]
    FrameMismatch {
        /// Smallest width over ranks.
        min_width: u32,
        /// Largest width over ranks.
        max_width: u32,
        /// Smallest height over ranks.
        min_height: u32,
        /// Largest height over ranks.
        max_height: u32,
    },
    /// A rank's [`PixelLists`] break an invariant (see [`PixelLists::validate`]). On other ranks
    /// `reason` only names the rank (the highest failing one).
    #[error("rank {rank}'s fragment lists are invalid: {reason}")]
    InvalidLists {
        /// The (highest) failing rank.
        rank: usize,
        /// What is wrong, as seen by that rank.
        reason: String,
    },
    /// A collective buffer would exceed what the communicator can carry (MPI: `i32::MAX`
    /// bytes).
    #[error("{what}: {bytes} bytes on some rank exceed the communicator's limit of {limit} bytes")]
    TooLarge {
        /// Which buffer.
        what: &'static str,
        /// Its size on this rank (0 when another rank hit the limit).
        bytes: u64,
        /// The limit.
        limit: u64,
    },
    /// [`composite_virtual_with`] in [`Mode::Icet`] needs one key per rank.
    #[error("{keys} IceT keys for {ranks} ranks")]
    KeyCount {
        /// Keys passed.
        keys: usize,
        /// Ranks passed.
        ranks: usize,
    },
}

/// One composited pixel as gathered on rank 0.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
struct PixelOut {
    rgba: [f32; 4],
    depth: f32,
    fragments: u32,
}
const PIXEL_OUT_BYTES: usize = std::mem::size_of::<PixelOut>();
const _: () = assert!(PIXEL_OUT_BYTES == 24);

/// Pixel range of rank `d` of `r` over `p` pixels: `[p·d/r, p·(d+1)/r)`.
pub fn pixel_range(p: usize, r: usize, d: usize) -> Range<usize> {
    let at = |i: usize| (p as u128 * i as u128 / r as u128) as usize;
    at(d)..at(d + 1)
}

/// A composited frame and what compositing it cost: `image` is an `Option<Image>` from
/// [`composite`] / [`composite_with`] (the image on rank 0, `None` elsewhere) and an [`Image`]
/// from [`composite_virtual_with`].
#[derive(Clone, Debug)]
pub struct Composited<I> {
    pub image: I,
    pub stats: CompositeStats,
}

/// Composites all ranks' lists into one image on rank 0, with full-precision fragments and the
/// automatic merge. `icet_key` is this rank's clusters' bounding-box distance to the camera,
/// used only by [`Mode::Icet`]. See [`composite_with`].
pub fn composite(
    comm: &dyn Comm,
    lists: &PixelLists,
    mode: Mode,
    icet_key: f64,
) -> Result<Composited<Option<Image>>, CompositeError> {
    composite_with(
        comm,
        lists,
        &CompositeParams {
            mode,
            ..CompositeParams::deep()
        },
        icet_key,
    )
}

/// Composites all ranks' lists into one image on rank 0 (`None` elsewhere).
///
/// Direct send over `R = comm.size()` contiguous pixel ranges ([`pixel_range`]): the ranks agree
/// on the counter width from the longest list (all-reduce max), exchange packed per-pixel
/// counters (all-to-all-v), prefix-sum them into offsets, exchange the fragments (all-to-all-v),
/// merge each pixel's `R` sorted lists in the total order (depth, cluster id, source rank,
/// position in the source list), composite front to back with [`over`], and gather the ranges on
/// rank 0. The result is bitwise the same for any `R` as long as each cluster's fragments live on
/// one rank, and equals [`composite_virtual`] over the same lists.
///
/// Input checks are agreed on by all ranks, so all return the same error. A panic on one rank
/// of several calls [`Comm::abort`], so that no rank waits forever.
pub fn composite_with(
    comm: &dyn Comm,
    lists: &PixelLists,
    params: &CompositeParams,
    icet_key: f64,
) -> Result<Composited<Option<Image>>, CompositeError> {
    let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        composite_ranked(comm, lists, params, icet_key)
    }));
    match run {
        Ok(r) => r,
        Err(p) if comm.size() > 1 => {
            let msg = p
                .downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| p.downcast_ref::<&str>().copied())
                .unwrap_or("panic");
            comm.abort(&format!("compositing panicked: {msg}"))
        }
        Err(p) => std::panic::resume_unwind(p),
    }
}

fn composite_ranked(
    comm: &dyn Comm,
    lists: &PixelLists,
    params: &CompositeParams,
    icet_key: f64,
) -> Result<Composited<Option<Image>>, CompositeError> {
    let t0 = Instant::now();
    let nr = comm.size();
    let me = comm.rank();
    let limit = comm.max_message_bytes() as u64;
    let mut st = CompositeStats::default();

    // Agreed input checks.
    let bad = lists.validate().err().map(|e| e.to_string());
    let bad_rank = comm.all_reduce_max_u32(bad.as_ref().map_or(0, |_| me as u32 + 1));
    let (w, h) = (lists.width, lists.height);
    let (wmax, hmax) = (comm.all_reduce_max_u32(w), comm.all_reduce_max_u32(h));
    let (wmin, hmin) = (!comm.all_reduce_max_u32(!w), !comm.all_reduce_max_u32(!h));
    if (wmin, hmin) != (wmax, hmax) {
        return Err(CompositeError::FrameMismatch {
            min_width: wmin,
            max_width: wmax,
            min_height: hmin,
            max_height: hmax,
        });
    }
    if bad_rank != 0 {
        let rank = bad_rank as usize - 1;
        return Err(CompositeError::InvalidLists {
            rank,
            reason: bad
                .filter(|_| rank == me)
                .unwrap_or_else(|| format!("see rank {rank}")),
        });
    }
    let pixels = lists.pixels();
    check_size("gathered frame", (pixels * PIXEL_OUT_BYTES) as u64, limit)?;

    let src = prepare(lists, params.mode);
    let max_list = comm.all_reduce_max_u32(src.max_list());
    let bits = counter_bits(max_list);
    st.max_list = max_list;
    st.counter_bits = bits;
    let ranges: Vec<Range<usize>> = (0..nr).map(|d| pixel_range(pixels, nr, d)).collect();
    let mine = ranges[me].clone();

    // Counter exchange.
    let tx = Instant::now();
    let (cbuf, ccounts) = pack_send_counts(&src, &ranges, bits, &mut st);
    let rcounts = vec![packed_len(mine.len(), bits); nr];
    let mut rbuf = vec![0u8; rcounts.iter().sum()];
    comm.all_to_all_v(&cbuf, &ccounts, &mut rbuf, &rcounts);
    count_transfer(&mut st, me, &ccounts, &rcounts);
    let offsets = unpack_offsets(&rbuf, bits, nr, mine.len(), &mut st);

    // Agreed size check of the fragment exchange.
    let bpf = params.encoding.bytes_per_fragment();
    let sfrags: Vec<usize> = ranges
        .iter()
        .map(|r| (src.offsets[r.end] - src.offsets[r.start]) as usize)
        .collect();
    let rfrags: Vec<usize> = (0..nr)
        .map(|s| offsets[(s + 1) * mine.len()] - offsets[s * mine.len()])
        .collect();
    let (sbytes, rbytes) = (
        (sfrags.iter().sum::<usize>() * bpf) as u64,
        (rfrags.iter().sum::<usize>() * bpf) as u64,
    );
    let big = (sbytes > limit || rbytes > limit) as u32;
    if nr == 1 && big != 0 || nr > 1 && comm.all_reduce_max_u32(big) != 0 {
        return Err(CompositeError::TooLarge {
            what: "fragment exchange",
            bytes: sbytes.max(rbytes) * big as u64,
            limit,
        });
    }

    // IceT keys: everybody learns everybody's.
    let order = match params.mode {
        Mode::Deep => None,
        Mode::Icet => {
            let send: Vec<u8> = (0..nr).flat_map(|_| icet_key.to_le_bytes()).collect();
            let mut recv = vec![0u8; 8 * nr];
            comm.all_to_all_v(&send, &vec![8; nr], &mut recv, &vec![8; nr]);
            count_transfer(&mut st, me, &vec![8; nr], &vec![8; nr]);
            let keys: Vec<f64> = recv
                .chunks_exact(8)
                .map(|b| f64::from_le_bytes(b.try_into().unwrap()))
                .collect();
            Some(icet_order(&keys))
        }
    };

    // Fragment exchange.
    let frags = {
        let scounts: Vec<usize> = sfrags.iter().map(|n| n * bpf).collect();
        let rcounts: Vec<usize> = rfrags.iter().map(|n| n * bpf).collect();
        let total = offsets[nr * mine.len()];
        st.fragments_sent = (sfrags.iter().sum::<usize>() - sfrags[me]) as u64;
        st.fragments_received = (total - rfrags[me]) as u64;
        count_transfer(&mut st, me, &scounts, &rcounts);
        match params.encoding {
            Encoding::Full => {
                let mut out = vec![Fragment::new(0.0, [0.0; 4], 0); total];
                comm.all_to_all_v(
                    bytemuck::cast_slice(&src.frags),
                    &scounts,
                    bytemuck::cast_slice_mut(&mut out),
                    &rcounts,
                );
                out
            }
            e => {
                let mut send = Vec::with_capacity(src.frags.len() * bpf);
                e.encode_into(&src.frags, &mut send);
                copied(&mut st, send.len());
                let mut recv = vec![0u8; total * bpf];
                comm.all_to_all_v(&send, &scounts, &mut recv, &rcounts);
                let mut out = vec![Fragment::new(0.0, [0.0; 4], 0); total];
                e.decode_into(&recv, &mut out);
                copied(&mut st, recv.len());
                out
            }
        }
    };
    st.seconds_exchange = tx.elapsed().as_secs_f64();

    let tm = Instant::now();
    let out = merge_range(
        &frags,
        &offsets,
        nr,
        mine.len(),
        order.as_deref(),
        params.merge,
    );
    st.fragments_composited = frags.len() as u64;
    st.seconds_merge = tm.elapsed().as_secs_f64();

    // Gather on rank 0.
    let gcounts: Vec<usize> = ranges.iter().map(|r| r.len() * PIXEL_OUT_BYTES).collect();
    let image = if me == 0 {
        let mut all = vec![PixelOut::default(); pixels];
        comm.gather_v(
            bytemuck::cast_slice(&out),
            Some((bytemuck::cast_slice_mut(&mut all), &gcounts)),
        );
        st.bytes_received += (pixels - mine.len()) as u64 * PIXEL_OUT_BYTES as u64;
        copied(&mut st, pixels * PIXEL_OUT_BYTES);
        Some(image_from(w, h, &all))
    } else {
        comm.gather_v(bytemuck::cast_slice(&out), None);
        st.bytes_sent += (mine.len() * PIXEL_OUT_BYTES) as u64;
        None
    };
    st.seconds = t0.elapsed().as_secs_f64();
    Ok(Composited { image, stats: st })
}

/// Merges several ranks' lists locally, without communication, as [`composite`] would over
/// `ranks.len()` real ranks (same bits), with full-precision fragments and the automatic merge.
/// `icet_keys` (one per rank) is used only by [`Mode::Icet`].
///
/// # Panics
/// On the errors [`composite_virtual_with`] returns.
pub fn composite_virtual(ranks: &[PixelLists], mode: Mode, icet_keys: &[f64]) -> Image {
    let params = CompositeParams {
        mode,
        ..CompositeParams::deep()
    };
    match composite_virtual_with(ranks, &params, icet_keys) {
        Ok(c) => c.image,
        Err(e) => panic!("composite_virtual: {e}"),
    }
}

/// [`composite_virtual`] with all parameters, returning the statistics summed over virtual
/// ranks. It runs every rank's steps of [`composite_with`] in turn (packing, counters, offsets,
/// encoding, merge) and moves the buffers by copying, so it also serves as a benchmark of
/// everything but the network.
pub fn composite_virtual_with(
    ranks: &[PixelLists],
    params: &CompositeParams,
    icet_keys: &[f64],
) -> Result<Composited<Image>, CompositeError> {
    let t0 = Instant::now();
    assert!(
        !ranks.is_empty(),
        "composite_virtual needs at least one rank"
    );
    let nr = ranks.len();
    let mut st = CompositeStats::default();
    let (w, h) = (ranks[0].width, ranks[0].height);
    if let Some(bad) = ranks.iter().find(|l| (l.width, l.height) != (w, h)) {
        return Err(CompositeError::FrameMismatch {
            min_width: w.min(bad.width),
            max_width: w.max(bad.width),
            min_height: h.min(bad.height),
            max_height: h.max(bad.height),
        });
    }
    for (rank, l) in ranks.iter().enumerate() {
        l.validate().map_err(|e| CompositeError::InvalidLists {
            rank,
            reason: e.to_string(),
        })?;
    }
    let order = match params.mode {
        Mode::Deep => None,
        Mode::Icet if icet_keys.len() != nr => {
            return Err(CompositeError::KeyCount {
                keys: icet_keys.len(),
                ranks: nr,
            })
        }
        Mode::Icet => Some(icet_order(icet_keys)),
    };
    let pixels = ranks[0].pixels();
    let srcs: Vec<Cow<PixelLists>> = ranks.iter().map(|l| prepare(l, params.mode)).collect();
    let max_list = srcs.iter().map(|s| s.max_list()).max().unwrap_or(0);
    let bits = counter_bits(max_list);
    st.max_list = max_list;
    st.counter_bits = bits;
    let ranges: Vec<Range<usize>> = (0..nr).map(|d| pixel_range(pixels, nr, d)).collect();
    let bpf = params.encoding.bytes_per_fragment();

    let tx = Instant::now();
    // What each virtual rank sends: packed counters and encoded fragments, blocks per destination.
    let sent: Vec<Sent> = srcs
        .iter()
        .map(|s| {
            let (c, cc) = pack_send_counts(s, &ranges, bits, &mut st);
            let f: Cow<[u8]> = match params.encoding {
                Encoding::Full => Cow::Borrowed(bytemuck::cast_slice(&s.frags)),
                e => {
                    let mut b = Vec::with_capacity(s.frags.len() * bpf);
                    e.encode_into(&s.frags, &mut b);
                    copied(&mut st, b.len());
                    Cow::Owned(b)
                }
            };
            (c, cc, f)
        })
        .collect();
    let mut seconds_exchange = tx.elapsed().as_secs_f64();

    let mut out: Vec<PixelOut> = Vec::with_capacity(pixels);
    for (d, range) in ranges.iter().enumerate() {
        let tx = Instant::now();
        let mut rbuf = Vec::new();
        for (s, (c, cc, _)) in sent.iter().enumerate() {
            let at: usize = cc[..d].iter().sum();
            rbuf.extend_from_slice(&c[at..at + cc[d]]);
            if s != d {
                st.bytes_sent += cc[d] as u64;
                st.bytes_received += cc[d] as u64;
            }
        }
        let offsets = unpack_offsets(&rbuf, bits, nr, range.len(), &mut st);
        let total = offsets[nr * range.len()];
        let mut frags = vec![Fragment::new(0.0, [0.0; 4], 0); total];
        {
            let dst: &mut [u8] = match params.encoding {
                Encoding::Full => bytemuck::cast_slice_mut(&mut frags),
                _ => &mut [],
            };
            let mut staging = Vec::new();
            let mut at_dst = 0;
            for (s, (_, _, f)) in sent.iter().enumerate() {
                let so = &srcs[s].offsets;
                let (a, b) = (so[range.start] as usize * bpf, so[range.end] as usize * bpf);
                match params.encoding {
                    Encoding::Full => dst[at_dst..at_dst + b - a].copy_from_slice(&f[a..b]),
                    _ => staging.extend_from_slice(&f[a..b]),
                }
                at_dst += b - a;
                if s != d {
                    st.bytes_sent += (b - a) as u64;
                    st.bytes_received += (b - a) as u64;
                    st.fragments_sent += ((b - a) / bpf) as u64;
                    st.fragments_received += ((b - a) / bpf) as u64;
                }
            }
            if params.encoding != Encoding::Full {
                params.encoding.decode_into(&staging, &mut frags);
                copied(&mut st, staging.len());
            }
        }
        seconds_exchange += tx.elapsed().as_secs_f64();
        let tm = Instant::now();
        out.extend(merge_range(
            &frags,
            &offsets,
            nr,
            range.len(),
            order.as_deref(),
            params.merge,
        ));
        st.seconds_merge += tm.elapsed().as_secs_f64();
        st.fragments_composited += total as u64;
        if d != 0 {
            st.bytes_sent += (range.len() * PIXEL_OUT_BYTES) as u64;
            st.bytes_received += (range.len() * PIXEL_OUT_BYTES) as u64;
        }
    }
    if params.mode == Mode::Icet {
        let k = 8 * (nr as u64) * (nr as u64 - 1);
        st.bytes_sent += k;
        st.bytes_received += k;
    }
    copied(&mut st, pixels * PIXEL_OUT_BYTES);
    let image = image_from(w, h, &out);
    st.seconds_exchange = seconds_exchange;
    st.seconds = t0.elapsed().as_secs_f64();
    Ok(Composited { image, stats: st })
}

/// What a virtual rank sends: packed counters, their block sizes, encoded fragments.
type Sent<'a> = (Vec<u8>, Vec<usize>, Cow<'a, [u8]>);

fn check_size(what: &'static str, bytes: u64, limit: u64) -> Result<(), CompositeError> {
    if bytes > limit {
        return Err(CompositeError::TooLarge { what, bytes, limit });
    }
    Ok(())
}

fn copied(st: &mut CompositeStats, bytes: usize) {
    st.host_copies += 1;
    st.host_copy_bytes += bytes as u64;
}

fn count_transfer(st: &mut CompositeStats, me: usize, send: &[usize], recv: &[usize]) {
    st.bytes_sent += (send.iter().sum::<usize>() - send[me]) as u64;
    st.bytes_received += (recv.iter().sum::<usize>() - recv[me]) as u64;
}

/// Sources in IceT blending order: nearest key first ([`f64::total_cmp`]), ties by rank.
fn icet_order(keys: &[f64]) -> Vec<u32> {
    let mut o: Vec<u32> = (0..keys.len() as u32).collect();
    o.sort_by(|&a, &b| {
        keys[a as usize]
            .total_cmp(&keys[b as usize])
            .then(a.cmp(&b))
    });
    o
}

/// The lists a rank sends: its own, or in [`Mode::Icet`] one collapsed fragment per pixel.
fn prepare(lists: &PixelLists, mode: Mode) -> Cow<'_, PixelLists> {
    match mode {
        Mode::Deep => Cow::Borrowed(lists),
        Mode::Icet => {
            let one: Vec<Option<Fragment>> = (0..lists.pixels())
                .into_par_iter()
                .map(|p| {
                    let l = lists.list(p);
                    let first = l.first()?;
                    let rgba = l.iter().fold([0.0; 4], |acc, f| over(acc, f.rgba));
                    Some(Fragment::new(first.depth, rgba, first.cluster))
                })
                .collect();
            let mut offsets = Vec::with_capacity(one.len() + 1);
            offsets.push(0u32);
            let frags: Vec<Fragment> = one
                .iter()
                .filter_map(|f| {
                    offsets.push(offsets.last().unwrap() + f.is_some() as u32);
                    *f
                })
                .collect();
            Cow::Owned(PixelLists {
                width: lists.width,
                height: lists.height,
                offsets,
                frags,
                overflowed: lists.overflowed,
            })
        }
    }
}

/// Packed counters of `src` for every destination range, and the block sizes.
fn pack_send_counts(
    src: &PixelLists,
    ranges: &[Range<usize>],
    bits: u32,
    st: &mut CompositeStats,
) -> (Vec<u8>, Vec<usize>) {
    let mut buf = Vec::with_capacity(ranges.iter().map(|r| packed_len(r.len(), bits)).sum());
    let mut counts = Vec::with_capacity(ranges.len());
    for r in ranges {
        let at = buf.len();
        pack_counts(
            src.offsets[r.start..=r.end].windows(2).map(|w| w[1] - w[0]),
            bits,
            &mut buf,
        );
        counts.push(buf.len() - at);
    }
    copied(st, buf.len());
    (buf, counts)
}

/// Unpacks the received counter blocks (one per source, `len` counters each) into offsets
/// `o[s·len + j]` of source `s`'s pixel `j` in the source-major fragment buffer
/// (`nr·len + 1` entries).
fn unpack_offsets(
    rbuf: &[u8],
    bits: u32,
    nr: usize,
    len: usize,
    st: &mut CompositeStats,
) -> Vec<usize> {
    let block = packed_len(len, bits);
    let mut counts = vec![0u32; nr * len];
    for s in 0..nr {
        unpack_counts(
            &rbuf[s * block..(s + 1) * block],
            bits,
            &mut counts[s * len..(s + 1) * len],
        );
    }
    copied(st, rbuf.len());
    let mut offsets = Vec::with_capacity(nr * len + 1);
    let mut at = 0usize;
    offsets.push(0);
    for c in counts {
        at += c as usize;
        offsets.push(at);
    }
    offsets
}

/// Merge key of a fragment from source `src`: (depth total order, cluster, source).
#[inline]
fn key(f: &Fragment, src: usize) -> u128 {
    ((depth_key(f.depth) as u128) << 64) | ((f.cluster as u128) << 32) | src as u128
}

#[derive(Default)]
struct Scratch {
    heads: Vec<(u128, usize, usize)>,
    heap: BinaryHeap<Reverse<(u128, usize, usize)>>,
}

/// Composites the `len` pixels whose lists from `nr` sources lie in `frags` at `offsets`
/// (see [`unpack_offsets`]). `order` is the IceT source order, `None` for deep merging.
fn merge_range(
    frags: &[Fragment],
    offsets: &[usize],
    nr: usize,
    len: usize,
    order: Option<&[u32]>,
    merge: Merge,
) -> Vec<PixelOut> {
    (0..len)
        .into_par_iter()
        .with_min_len(256)
        .map_init(Scratch::default, |sc, j| {
            let list = |s: usize| offsets[s * len + j]..offsets[s * len + j + 1];
            let mut px = PixelOut {
                rgba: [0.0; 4],
                depth: f32::INFINITY,
                fragments: 0,
            };
            let mut add = |f: &Fragment| {
                px.rgba = over(px.rgba, f.rgba);
                px.fragments += 1;
                if f.depth.total_cmp(&px.depth).is_lt() {
                    px.depth = f.depth;
                }
            };
            if let Some(order) = order {
                for &s in order {
                    for f in &frags[list(s as usize)] {
                        add(f);
                    }
                }
                return px;
            }
            sc.heads.clear();
            for s in 0..nr {
                let r = list(s);
                if !r.is_empty() {
                    sc.heads.push((key(&frags[r.start], s), r.start, r.end));
                }
            }
            let heap = match merge {
                Merge::Auto => sc.heads.len() > SCAN_MAX_LISTS,
                Merge::Scan => false,
                Merge::Heap => true,
            };
            if heap {
                sc.heap.clear();
                sc.heap.extend(sc.heads.iter().map(|&h| Reverse(h)));
                while let Some(Reverse((k, at, end))) = sc.heap.pop() {
                    add(&frags[at]);
                    if at + 1 < end {
                        let src = (k & 0xFFFF_FFFF) as usize;
                        sc.heap
                            .push(Reverse((key(&frags[at + 1], src), at + 1, end)));
                    }
                }
            } else {
                let heads = &mut sc.heads;
                while heads.len() > 1 {
                    let mut m = 0;
                    for i in 1..heads.len() {
                        if heads[i].0 < heads[m].0 {
                            m = i;
                        }
                    }
                    let (k, at, end) = heads[m];
                    add(&frags[at]);
                    if at + 1 < end {
                        let src = (k & 0xFFFF_FFFF) as usize;
                        heads[m] = (key(&frags[at + 1], src), at + 1, end);
                    } else {
                        heads.swap_remove(m);
                    }
                }
                if let Some(&(_, at, end)) = heads.first() {
                    frags[at..end].iter().for_each(&mut add);
                }
            }
            px
        })
        .collect()
}

fn image_from(width: u32, height: u32, px: &[PixelOut]) -> Image {
    Image {
        width,
        height,
        rgba: px.iter().map(|p| p.rgba).collect(),
        depth: px.iter().map(|p| p.depth).collect(),
        fragments: px.iter().map(|p| p.fragments).collect(),
    }
}
