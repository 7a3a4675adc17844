//! The colour legend drawn into screenshots (`--legend`): a horizontal scalar bar near the
//! bottom of the frame, framed in white, with the range's end values under its ends in a
//! 3 × 5 pixel font. Drawn into the 8-bit sRGB pixels after they are read back, so the frame
//! outside the legend keeps the bytes `shellmarch render` writes.
//!
//! Geometry for a `w` × `h` frame (integer division): font pixel `k = max(1, h / 120)`, margin
//! `m = max(2, h / 40)`, bar height `b = max(3, h / 24)`; the bar covers columns
//! `w/5 .. w − w/5` and the rows `h − m − 6k − b .. h − m − 6k`, its frame one pixel outside
//! it; the labels (5k rows) start `k + 1` rows below the bar (the lower value under its left
//! end, the upper one ending at its right end).

use crate::state::colour_at;

/// Rows of each glyph, 3 columns (bit 2 is the left one).
const GLYPHS: [(char, [u8; 5]); 14] = [
    ('0', [0b111, 0b101, 0b101, 0b101, 0b111]),
    ('1', [0b010, 0b110, 0b010, 0b010, 0b111]),
    ('2', [0b111, 0b001, 0b111, 0b100, 0b111]),
    ('3', [0b111, 0b001, 0b111, 0b001, 0b111]),
    ('4', [0b101, 0b101, 0b111, 0b001, 0b001]),
    ('5', [0b111, 0b100, 0b111, 0b001, 0b111]),
    ('6', [0b111, 0b100, 0b111, 0b101, 0b111]),
    ('7', [0b111, 0b001, 0b001, 0b001, 0b001]),
    ('8', [0b111, 0b101, 0b111, 0b101, 0b111]),
    ('9', [0b111, 0b101, 0b111, 0b001, 0b111]),
    ('.', [0b000, 0b000, 0b000, 0b000, 0b010]),
    ('-', [0b000, 0b000, 0b111, 0b000, 0b000]),
    ('+', [0b000, 0b010, 0b111, 0b010, 0b000]),
    ('e', [0b111, 0b100, 0b111, 0b100, 0b111]),
];

/// A value as the legend prints it: up to three decimals in [0.01, 10000), else `1.23e5`.
pub fn label(v: f64) -> String {
    let a = v.abs();
    if v == 0.0 {
        "0".into()
    } else if (1e-2..1e4).contains(&a) {
        let t = format!("{v:.3}");
        t.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        format!("{v:.2e}")
    }
}

fn put(rgba: &mut [u8], w: u32, h: u32, x: i64, y: i64, c: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as u32) < w && (y as u32) < h {
        let i = 4 * (y as usize * w as usize + x as usize);
        rgba[i..i + 4].copy_from_slice(&[c[0], c[1], c[2], 255]);
    }
}

/// Draws `text` with its top-left corner at (x, y), font pixel `k`, in white.
fn text(rgba: &mut [u8], w: u32, h: u32, x: i64, y: i64, k: i64, s: &str) {
    for (n, ch) in s.chars().enumerate() {
        let Some((_, rows)) = GLYPHS.iter().find(|(c, _)| *c == ch) else {
            continue;
        };
        let gx = x + 4 * k * n as i64;
        for (r, bits) in rows.iter().enumerate() {
            for col in 0..3 {
                if bits & (0b100 >> col) != 0 {
                    for dy in 0..k {
                        for dx in 0..k {
                            put(
                                rgba,
                                w,
                                h,
                                gx + col * k + dx,
                                y + r as i64 * k + dy,
                                [255; 3],
                            );
                        }
                    }
                }
            }
        }
    }
}

/// Width in pixels of `s` in the font at pixel `k` (no trailing space).
fn text_width(s: &str, k: i64) -> i64 {
    (4 * k * s.chars().count() as i64 - k).max(0)
}

/// Draws the legend of the transfer function `points` over `range` into a `w` × `h` frame of
/// 8-bit RGBA (rows from the top): the colours (linear, sRGB-encoded like the frame) opaque.
pub fn draw(rgba: &mut [u8], w: u32, h: u32, points: &[[f64; 5]], range: [f64; 2]) {
    if points.is_empty() || rgba.len() < 4 * w as usize * h as usize {
        return;
    }
    let (wi, hi) = (w as i64, h as i64);
    let k = (hi / 120).max(1);
    let m = (hi / 40).max(2);
    let b = (hi / 24).max(3);
    let (x0, x1) = (wi / 5, wi - wi / 5);
    let bottom = hi - m - 6 * k;
    let top = bottom - b;
    if x1 <= x0 || top < 1 {
        return;
    }
    let enc = |x: f64| (shellmarch_render::output::srgb(x.clamp(0.0, 1.0)) * 255.0 + 0.5) as u8;
    for x in x0..x1 {
        let s = (x - x0) as f64 / (x1 - x0 - 1).max(1) as f64;
        let c = colour_at(points, s);
        let px = [enc(c[1]), enc(c[2]), enc(c[3])];
        for y in top..bottom {
            put(rgba, w, h, x, y, px);
        }
    }
    for x in x0 - 1..=x1 {
        put(rgba, w, h, x, top - 1, [255; 3]);
        put(rgba, w, h, x, bottom, [255; 3]);
    }
    for y in top..bottom {
        put(rgba, w, h, x0 - 1, y, [255; 3]);
        put(rgba, w, h, x1, y, [255; 3]);
    }
    let (lo, hi_text) = (label(range[0]), label(range[1]));
    let y = bottom + k + 1;
    text(rgba, w, h, x0, y, k, &lo);
    let right = x1 - text_width(&hi_text, k);
    // The upper value only where it does not run into the lower one.
    if right > x0 + text_width(&lo, k) + 2 * k {
        text(rgba, w, h, right, y, k, &hi_text);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn labels_are_short() {
        assert_eq!(label(0.0), "0");
        assert_eq!(label(0.25), "0.25");
        assert_eq!(label(-3.5), "-3.5");
        assert_eq!(label(120.0), "120");
        assert_eq!(label(123456.0), "1.23e5");
        assert_eq!(label(-0.0004), "-4.00e-4");
    }

    #[test]
    fn the_bar_sits_at_the_bottom_and_leaves_the_rest() {
        // 64 × 48: k = 1, m = 2, b = 3; bar columns 12 .. 52, rows 37 .. 40 (48 − 2 − 6 − 3 = 37);
        // frame rows 36 and 40, columns 11 and 52; labels from row 42 (40 + 1 + 1).
        let (w, h) = (64u32, 48u32);
        let mut px = vec![0u8; (4 * w * h) as usize];
        let red_to_blue = [[0.0, 1.0, 0.0, 0.0, 0.1], [1.0, 0.0, 0.0, 1.0, 0.9]];
        draw(&mut px, w, h, &red_to_blue, [0.0, 1.0]);
        let at = |x: u32, y: u32| {
            let i = (4 * (y * w + x)) as usize;
            [px[i], px[i + 1], px[i + 2], px[i + 3]]
        };
        // Above the frame: untouched.
        assert!(px[..(4 * w * 36) as usize].iter().all(|&b| b == 0));
        assert_eq!(at(12, 38), [255, 0, 0, 255]);
        assert_eq!(at(51, 38), [0, 0, 255, 255]);
        assert_eq!(at(11, 38), [255, 255, 255, 255]);
        assert_eq!(at(30, 36), [255, 255, 255, 255]);
        assert_eq!(at(30, 40), [255, 255, 255, 255]);
        // Left and right of the frame: untouched.
        assert_eq!(at(5, 38), [0, 0, 0, 0]);
        assert_eq!(at(60, 38), [0, 0, 0, 0]);
        // "0" at columns 12 … 14 from row 42: its top row is lit, its middle centre is not.
        assert_eq!(at(12, 42), [255, 255, 255, 255]);
        assert_eq!(at(13, 44), [0, 0, 0, 0]);
        // "1" ends at column 51 (52 − 3 + 2): its bottom row 46 is lit there.
        assert_eq!(at(51, 46), [255, 255, 255, 255]);
    }
}
