//! Per-pixel fragment counters packed to 2, 4, 8 or 32 bits for the counter exchange.
//!
//! Layout: counter `i` of a block occupies bits `[i·b, (i+1)·b)` of the block, counting from the
//! least significant bit of byte 0 (so for `b < 8`, counter 0 is the low bits of byte 0); for
//! `b = 32` each counter is a little-endian `u32`. A block of `n` counters takes
//! `ceil(n·b / 8)` bytes, and every block (one per destination rank) starts on a byte.

/// The narrowest counter width (2, 4, 8 or 32 bits) that holds `max_list`.
pub fn counter_bits(max_list: u32) -> u32 {
    match max_list {
        0..=3 => 2,
        4..=15 => 4,
        16..=255 => 8,
        _ => 32,
    }
}

/// Bytes taken by `n` counters of `bits` bits.
pub fn packed_len(n: usize, bits: u32) -> usize {
    (n * bits as usize).div_ceil(8)
}

/// Appends `counts` packed to `bits` bits to `out`.
///
/// # Panics
/// If `bits` is not 2, 4, 8 or 32, or a count does not fit (a caller bug: the width comes from
/// the all-ranks maximum).
pub fn pack_counts(counts: impl ExactSizeIterator<Item = u32>, bits: u32, out: &mut Vec<u8>) {
    match bits {
        32 => {
            for c in counts {
                out.extend_from_slice(&c.to_le_bytes());
            }
        }
        2 | 4 | 8 => {
            let per_byte = 8 / bits;
            let max = (1u32 << bits) - 1;
            let start = out.len();
            out.resize(start + packed_len(counts.len(), bits), 0);
            for (i, c) in counts.enumerate() {
                assert!(c <= max, "count {c} does not fit {bits} bits");
                let i = i as u32;
                out[start + (i / per_byte) as usize] |= (c as u8) << ((i % per_byte) * bits);
            }
        }
        _ => panic!("counter width {bits} is not 2, 4, 8 or 32"),
    }
}

/// Unpacks `out.len()` counters of `bits` bits from `bytes` (exactly `packed_len` bytes).
///
/// # Panics
/// If `bytes` has the wrong length or `bits` is not 2, 4, 8 or 32.
pub fn unpack_counts(bytes: &[u8], bits: u32, out: &mut [u32]) {
    assert_eq!(
        bytes.len(),
        packed_len(out.len(), bits),
        "packed counter block length"
    );
    match bits {
        32 => {
            for (o, b) in out.iter_mut().zip(bytes.chunks_exact(4)) {
                *o = u32::from_le_bytes(b.try_into().unwrap());
            }
        }
        2 | 4 | 8 => {
            let per_byte = 8 / bits;
            let mask = ((1u32 << bits) - 1) as u8;
            for (i, o) in out.iter_mut().enumerate() {
                let i = i as u32;
                *o = ((bytes[(i / per_byte) as usize] >> ((i % per_byte) * bits)) & mask) as u32;
            }
        }
        _ => panic!("counter width {bits} is not 2, 4, 8 or 32"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn widths() {
        assert_eq!(counter_bits(0), 2);
        assert_eq!(counter_bits(3), 2);
        assert_eq!(counter_bits(4), 4);
        assert_eq!(counter_bits(15), 4);
        assert_eq!(counter_bits(16), 8);
        assert_eq!(counter_bits(255), 8);
        assert_eq!(counter_bits(256), 32);
        assert_eq!(counter_bits(u32::MAX), 32);
    }

    #[test]
    fn round_trip_all_widths_including_max() {
        for (bits, max) in [(2u32, 3u32), (4, 15), (8, 255), (32, u32::MAX)] {
            for n in [0usize, 1, 2, 3, 4, 5, 7, 8, 9, 31, 33, 100] {
                // A pattern that hits 0, max and values in between, in every slot position.
                let counts: Vec<u32> = (0..n)
                    .map(|i| match i % 4 {
                        0 => max,
                        1 => 0,
                        2 => max / 2 + 1,
                        _ => (i as u32).wrapping_mul(2_654_435_761) % max,
                    })
                    .collect();
                let mut out = vec![0xAB]; // a prefix that must survive
                pack_counts(counts.iter().copied(), bits, &mut out);
                assert_eq!(out.len(), 1 + packed_len(n, bits));
                assert_eq!(out[0], 0xAB);
                let mut back = vec![0; n];
                unpack_counts(&out[1..], bits, &mut back);
                assert_eq!(back, counts, "bits {bits} n {n}");
            }
        }
    }

    #[test]
    fn bit_layout_is_lsb_first() {
        let mut out = Vec::new();
        pack_counts([1u32, 2, 3, 0, 3].into_iter(), 2, &mut out);
        assert_eq!(out, vec![0b00_11_10_01, 0b11]);
        let mut out = Vec::new();
        pack_counts([0xAu32, 0x5, 0xF].into_iter(), 4, &mut out);
        assert_eq!(out, vec![0x5A, 0x0F]);
    }

    #[test]
    #[should_panic(expected = "does not fit")]
    fn overflowing_count_panics() {
        pack_counts([4u32].into_iter(), 2, &mut Vec::new());
    }
}
