//! Parallel LSD radix sort on a bit range of a 128-bit key.
//!
//! Face keys are short (3 or 4 vertex ids of `⌈log₂ n⌉` bits each), so sorting only the bits that
//! can differ — and skipping any pass whose digit is the same for every item — does far less work
//! than a comparison sort on the full item. Each pass is a classic two-sweep counting sort: per
//! chunk histograms in parallel, an exclusive prefix over (digit, chunk), then a parallel scatter
//! where every chunk writes to its own disjoint output ranges. The sort is stable, so equal keys
//! keep their input order (face slot order), which makes the result deterministic.

use bytemuck::Zeroable;
use rayon::prelude::*;

const DIGIT_BITS: u32 = 8;
const BUCKETS: usize = 1 << DIGIT_BITS;

/// A pointer that chunks of a parallel scatter write through; each index is written by exactly
/// one chunk (the offsets computed from the histograms are disjoint).
#[derive(Clone, Copy)]
struct SharedMut<T>(*mut T);
unsafe impl<T: Send> Send for SharedMut<T> {}
unsafe impl<T: Send> Sync for SharedMut<T> {}

/// Sorts `v` stably by bits `[lo, lo + bits)` of `key(item)`.
pub(crate) fn radix_sort_by_key<T, K>(v: &mut Vec<T>, lo: u32, bits: u32, key: K)
where
    T: Copy + Send + Sync + Zeroable,
    K: Fn(&T) -> u128 + Sync,
{
    let n = v.len();
    if n < 2 || bits == 0 {
        return;
    }
    if n < 1 << 14 {
        // Small inputs: the fixed cost of the passes dominates.
        let mask = mask(bits);
        v.sort_by_key(|x| (key(x) >> lo) & mask);
        return;
    }
    let threads = rayon::current_num_threads().max(1);
    let chunks = (threads * 4).min(n.div_ceil(4096)).max(1);
    let chunk_len = n.div_ceil(chunks);
    let mut buf: Vec<T> = bytemuck::zeroed_vec(n);
    let mut src_is_v = true;
    let passes = bits.div_ceil(DIGIT_BITS);
    let mut hist = vec![[0usize; BUCKETS]; chunks];
    for p in 0..passes {
        let shift = lo + p * DIGIT_BITS;
        let width = DIGIT_BITS.min(bits - p * DIGIT_BITS);
        let dmask = (1u128 << width) - 1;
        let digit = |x: &T| ((key(x) >> shift) & dmask) as usize;
        let (src, dst): (&[T], &mut [T]) = if src_is_v {
            (&v[..], &mut buf[..])
        } else {
            (&buf[..], &mut v[..])
        };
        hist.par_iter_mut()
            .zip(src.par_chunks(chunk_len))
            .for_each(|(h, c)| {
                *h = [0; BUCKETS];
                for x in c {
                    h[digit(x)] += 1;
                }
            });
        // Skip a pass where every item has the same digit: it would be the identity.
        let mut total = [0usize; BUCKETS];
        for h in &hist {
            for d in 0..BUCKETS {
                total[d] += h[d];
            }
        }
        if total.contains(&n) {
            continue;
        }
        let mut run = 0usize;
        for d in 0..BUCKETS {
            for h in hist.iter_mut() {
                let c = h[d];
                h[d] = run;
                run += c;
            }
        }
        let out = SharedMut(dst.as_mut_ptr());
        hist.par_iter_mut()
            .zip(src.par_chunks(chunk_len))
            .for_each(|(off, c)| {
                #[allow(clippy::redundant_locals)] // capture the Sync wrapper, not its raw pointer
                let out = out;
                for x in c {
                    let d = digit(x);
                    // SAFETY: `off[d]` ranges of different chunks and digits are disjoint and
                    // lie inside `0..n` (they partition it), so every write is in bounds and
                    // no index is written twice.
                    unsafe { out.0.add(off[d]).write(*x) };
                    off[d] += 1;
                }
            });
        src_is_v = !src_is_v;
    }
    if !src_is_v {
        std::mem::swap(v, &mut buf);
    }
}

/// Sorts `v` by `Ord` with one MSD counting pass on the top `top` bits of the key bits
/// `[lo, lo + bits)` of `key(item)`, then a comparison sort inside every bucket.
///
/// For face keys the top bits are (mostly) the face's smallest vertex id, so the buckets are a
/// vertex's few faces: one histogram sweep, one scatter and many tiny cache-resident sorts. The
/// result is the same as `v.sort_unstable()` provided the key order agrees with `Ord` (as it does
/// for the face items: key in the high bits, slot below).
pub(crate) fn bucket_sort_by_key<T, K>(v: &mut Vec<T>, lo: u32, bits: u32, top: u32, key: K)
where
    T: Copy + Send + Sync + Zeroable + Ord,
    K: Fn(&T) -> u128 + Sync,
{
    let n = v.len();
    // No more buckets than items, and at most 2^24 (64 MiB of counters per chunk).
    let top = top.min(bits).min(24).min(usize::BITS - n.leading_zeros());
    if n < 1 << 14 || top == 0 {
        v.par_sort_unstable();
        return;
    }
    let nb = 1usize << top;
    let shift = lo + bits - top;
    let bmask = (nb - 1) as u128;
    let bucket = |x: &T| ((key(x) >> shift) & bmask) as usize;
    // Per-chunk counters cost chunks × buckets words: keep that bounded.
    let threads = rayon::current_num_threads().max(1);
    let chunks = threads
        .min((1usize << 26) / nb)
        .clamp(1, n.div_ceil(1 << 12));
    let chunk_len = n.div_ceil(chunks);
    let mut hist: Vec<Vec<u32>> = v
        .par_chunks(chunk_len)
        .map(|c| {
            let mut h = vec![0u32; nb];
            for x in c {
                h[bucket(x)] += 1;
            }
            h
        })
        .collect();
    let mut starts = vec![0usize; nb + 1];
    let mut run = 0usize;
    for d in 0..nb {
        starts[d] = run;
        for h in hist.iter_mut() {
            let c = h[d] as usize;
            h[d] = run as u32;
            run += c;
        }
    }
    starts[nb] = run;
    assert!(
        n <= u32::MAX as usize,
        "bucket_sort_by_key: at most 2^32 items"
    );
    let mut out: Vec<T> = bytemuck::zeroed_vec(n);
    let dst = SharedMut(out.as_mut_ptr());
    hist.par_iter_mut()
        .zip(v.par_chunks(chunk_len))
        .for_each(|(off, c)| {
            #[allow(clippy::redundant_locals)] // capture the Sync wrapper, not its raw pointer
            let dst = dst;
            for x in c {
                let d = bucket(x);
                // SAFETY: the offsets of different chunks and buckets are disjoint ranges that
                // partition 0..n; each is written once.
                unsafe { dst.0.add(off[d] as usize).write(*x) };
                off[d] += 1;
            }
        });
    drop(hist);
    // Sort the buckets, grouped into about equal shares of items.
    let groups = threads * 16;
    let mut slices: Vec<(&mut [T], &[usize])> = Vec::with_capacity(groups);
    let mut rest: &mut [T] = &mut out[..];
    let mut b0 = 0usize;
    while b0 < nb {
        let target = starts[b0] + n.div_ceil(groups);
        let mut b1 = b0 + 1;
        while b1 < nb && starts[b1] < target {
            b1 += 1;
        }
        let (mine, r) = std::mem::take(&mut rest).split_at_mut(starts[b1] - starts[b0]);
        rest = r;
        slices.push((mine, &starts[b0..=b1]));
        b0 = b1;
    }
    slices.into_par_iter().for_each(|(s, st)| {
        let base = st[0];
        for w in st.windows(2) {
            let b = &mut s[w[0] - base..w[1] - base];
            if b.len() > 1 {
                b.sort_unstable();
            }
        }
    });
    *v = out;
}

fn mask(bits: u32) -> u128 {
    if bits >= 128 {
        u128::MAX
    } else {
        (1u128 << bits) - 1
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn splitmix(s: &mut u64) -> u64 {
        *s = s.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = *s;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    #[test]
    fn bucket_sort_matches_sort_unstable() {
        let mut s = 9;
        for &(n, lo, bits, top) in &[
            (100_000usize, 20u32, 61u32, 22u32),
            (70_000, 0, 128, 26),
            (50_000, 3, 5, 5),
        ] {
            let v: Vec<u128> = (0..n)
                .map(|_| {
                    ((splitmix(&mut s) as u128) << 64 | splitmix(&mut s) as u128)
                        % (1u128 << (lo + bits).min(127))
                })
                .collect();
            let mut a = v.clone();
            bucket_sort_by_key(&mut a, lo, bits, top, |x| *x);
            let mut b = v.clone();
            b.sort_unstable();
            assert_eq!(a, b, "n={n} lo={lo} bits={bits}");
        }
    }

    #[test]
    fn matches_a_stable_comparison_sort() {
        let mut s = 7;
        for &(n, lo, bits) in &[
            (100_000usize, 20u32, 61u32),
            (70_000, 0, 128),
            (50_000, 3, 5),
        ] {
            let m = mask(bits);
            let v: Vec<u128> = (0..n)
                .map(|_| {
                    let x = ((splitmix(&mut s) as u128) << 64) | splitmix(&mut s) as u128;
                    // Few distinct keys spread over the key bits, random bits elsewhere: stability
                    // and the ignored bits both matter.
                    let k = ((splitmix(&mut s) % 97) as u128)
                        .wrapping_mul(0x9E37_79B9_7F4A_7C15_F39C_C060_5CED_C835)
                        & m;
                    (x & !(m << lo)) | (k << lo)
                })
                .collect();
            let mut a = v.clone();
            radix_sort_by_key(&mut a, lo, bits, |x| *x);
            let mut b = v.clone();
            b.sort_by_key(|x| (x >> lo) & m);
            assert_eq!(a, b, "n={n} lo={lo} bits={bits}");
        }
    }
}
