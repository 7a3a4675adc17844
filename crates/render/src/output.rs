//! EXR and PNG output, written atomically (temporary file in the same folder, then rename).

use shellmarch_composite::Image;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum OutputError {
    #[error("{path}: cannot write: {message}")]
    Write { path: PathBuf, message: String },
    /// An EXR could not be read ([`read_exr_channels`]).
    #[error("{path}: cannot read EXR")]
    ReadExr {
        path: PathBuf,
        source: exr::error::Error,
    },
    /// An EXR with no layer.
    #[error("{path}: no layer")]
    NoLayer { path: PathBuf },
}

/// The channels of an EXR ([`read_exr_channels`]), by name.
pub struct ExrChannels {
    pub width: usize,
    pub height: usize,
    pub channels: std::collections::BTreeMap<String, Vec<f32>>,
}

/// Extra per-pixel channels written beside RGBA and Z.
pub struct Diagnostics<'a> {
    /// Element steps per pixel on this rank (rank 0's own clusters when run under MPI).
    pub steps: Option<&'a [u32]>,
}

fn tmp_path(path: &Path) -> PathBuf {
    let mut name = path
        .file_name()
        .map(|n| n.to_os_string())
        .unwrap_or_default();
    name.push(format!(".tmp{}", std::process::id()));
    path.with_file_name(name)
}

fn atomic<F: FnOnce(&Path) -> Result<(), String>>(
    path: &Path,
    write: F,
) -> Result<(), OutputError> {
    let tmp = tmp_path(path);
    let res = write(&tmp).and_then(|_| std::fs::rename(&tmp, path).map_err(|e| e.to_string()));
    if let Err(message) = res {
        let _ = std::fs::remove_file(&tmp);
        return Err(OutputError::Write {
            path: path.into(),
            message,
        });
    }
    Ok(())
}

/// EXR: R, G, B, A (f32, premultiplied, linear), Z (depth of the first fragment, +inf where
/// none), `fragments` (fragments per pixel across ranks), `steps` (element steps).
pub fn write_exr(path: &Path, img: &Image, diag: &Diagnostics) -> Result<(), OutputError> {
    use exr::prelude::*;
    let (w, h) = (img.width as usize, img.height as usize);
    let ch = |k: usize| -> Vec<f32> { img.rgba.iter().map(|p| p[k]).collect() };
    let mut list: Vec<AnyChannel<FlatSamples>> = vec![
        AnyChannel::new("R", FlatSamples::F32(ch(0))),
        AnyChannel::new("G", FlatSamples::F32(ch(1))),
        AnyChannel::new("B", FlatSamples::F32(ch(2))),
        AnyChannel::new("A", FlatSamples::F32(ch(3))),
        AnyChannel::new("Z", FlatSamples::F32(img.depth.clone())),
        AnyChannel::new(
            "fragments",
            FlatSamples::F32(img.fragments.iter().map(|&c| c as f32).collect()),
        ),
    ];
    if let Some(s) = diag.steps {
        list.push(AnyChannel::new(
            "steps",
            FlatSamples::F32(s.iter().map(|&c| c as f32).collect()),
        ));
    }
    let layer = Layer::new(
        (w, h),
        LayerAttributes::named("shellmarch"),
        // Increasing line order: the parallel compressor then writes chunks sorted, so the same
        // image always gives the same file bytes (Unspecified writes them as threads finish).
        Encoding {
            line_order: LineOrder::Increasing,
            ..Encoding::FAST_LOSSLESS
        },
        AnyChannels::sort(SmallVec::from_vec(list)),
    );
    let image = exr::image::Image::from_layer(layer);
    atomic(path, |tmp| {
        image.write().to_file(tmp).map_err(|e| e.to_string())
    })
}

/// Reads the named f32 channels of an EXR written by [`write_exr`] (for tests and tools).
pub fn read_exr_channels(path: &Path) -> Result<ExrChannels, OutputError> {
    use exr::prelude::*;
    let img = read_all_flat_layers_from_file(path).map_err(|source| OutputError::ReadExr {
        path: path.into(),
        source,
    })?;
    let layer = img
        .layer_data
        .first()
        .ok_or_else(|| OutputError::NoLayer { path: path.into() })?;
    let size = layer.size;
    let mut out = std::collections::BTreeMap::new();
    for c in &layer.channel_data.list {
        let v: Vec<f32> = match &c.sample_data {
            FlatSamples::F32(v) => v.clone(),
            FlatSamples::F16(v) => v.iter().map(|x| x.to_f32()).collect(),
            FlatSamples::U32(v) => v.iter().map(|&x| x as f32).collect(),
        };
        out.insert(c.name.to_string(), v);
    }
    Ok(ExrChannels {
        width: size.0,
        height: size.1,
        channels: out,
    })
}

/// PNG: composited over `background` (straight RGBA, linear), sRGB-encoded, 8-bit RGBA.
pub fn write_png(path: &Path, img: &Image, background: [f64; 4]) -> Result<(), OutputError> {
    write_rgba8_png(path, img.width, img.height, &png_rgba8(img, background))
}

/// 8-bit RGBA rows (from the top) as a PNG, written to a temporary file and renamed into
/// place (a failed write leaves no partial file).
pub fn write_rgba8_png(
    path: &Path,
    width: u32,
    height: u32,
    rgba: &[u8],
) -> Result<(), OutputError> {
    atomic(path, |tmp| {
        image::save_buffer_with_format(
            tmp,
            rgba,
            width,
            height,
            image::ColorType::Rgba8,
            image::ImageFormat::Png,
        )
        .map_err(|e| e.to_string())
    })
}

/// The pixels [`write_png`] writes: composited over `background`, sRGB-encoded, 8-bit RGBA,
/// rows from the top.
pub fn png_rgba8(img: &Image, background: [f64; 4]) -> Vec<u8> {
    use rayon::prelude::*;
    let mut buf = vec![0u8; img.rgba.len() * 4];
    // Each pixel's four bytes depend on that pixel alone: rows of pixels in parallel give the
    // same bytes as one loop.
    buf.par_chunks_mut(4 * 4096)
        .zip(img.rgba.par_chunks(4096))
        .for_each(|(out, px)| {
            for (o, p) in out.chunks_exact_mut(4).zip(px) {
                let a = p[3] as f64;
                let ba = background[3];
                let out_a = a + (1.0 - a) * ba;
                for k in 0..3 {
                    let c = p[k] as f64 + (1.0 - a) * background[k] * ba;
                    let straight = if out_a > 0.0 { c / out_a } else { 0.0 };
                    o[k] = (srgb(straight) * 255.0 + 0.5).clamp(0.0, 255.0) as u8;
                }
                o[3] = (out_a * 255.0 + 0.5).clamp(0.0, 255.0) as u8;
            }
        });
    buf
}

/// A heat map PNG of per-pixel counts (black = 0, through red and yellow to white = max).
pub fn write_heatmap(
    path: &Path,
    width: u32,
    height: u32,
    counts: &[u32],
) -> Result<(), OutputError> {
    let max = counts.iter().copied().max().unwrap_or(0).max(1) as f64;
    let mut buf = Vec::with_capacity(counts.len() * 3);
    for &c in counts {
        let x = c as f64 / max;
        let r = (3.0 * x).min(1.0);
        let g = (3.0 * x - 1.0).clamp(0.0, 1.0);
        let b = (3.0 * x - 2.0).clamp(0.0, 1.0);
        buf.extend([(r * 255.0) as u8, (g * 255.0) as u8, (b * 255.0) as u8]);
    }
    atomic(path, |tmp| {
        image::save_buffer_with_format(
            tmp,
            &buf,
            width,
            height,
            image::ColorType::Rgb8,
            image::ImageFormat::Png,
        )
        .map_err(|e| e.to_string())
    })
}

/// Linear → sRGB transfer function.
pub fn srgb(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    if x <= 0.003_130_8 {
        12.92 * x
    } else {
        1.055 * x.powf(1.0 / 2.4) - 0.055
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The same image written twice gives the same bytes (EXR chunks are compressed in
    /// parallel; without a fixed line order they land in the file in the order threads
    /// finish), and it reads back unchanged.
    #[test]
    fn exr_bytes_are_deterministic_and_round_trip() {
        let (w, h) = (517u32, 389u32); // many 64×64 tiles, ragged edges
        let n = (w * h) as usize;
        let hash = |i: usize, k: usize| ((i * 2654435761 + k * 40503) % 1000) as f32 / 999.0;
        let img = Image {
            width: w,
            height: h,
            rgba: (0..n)
                .map(|i| [hash(i, 0), hash(i, 1), hash(i, 2), hash(i, 3)])
                .collect(),
            depth: (0..n)
                .map(|i| {
                    if i % 7 == 0 {
                        f32::INFINITY
                    } else {
                        i as f32 * 0.25
                    }
                })
                .collect(),
            fragments: (0..n).map(|i| (i % 13) as u32).collect(),
        };
        let steps: Vec<u32> = (0..n as u32).map(|i| i % 101).collect();
        let diag = Diagnostics {
            steps: Some(&steps),
        };
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("a.exr"), dir.path().join("b.exr"));
        let mut first: Option<Vec<u8>> = None;
        for _ in 0..4 {
            write_exr(&a, &img, &diag).unwrap();
            write_exr(&b, &img, &diag).unwrap();
            let (ba, bb) = (std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
            assert_eq!(ba, bb, "two writes of one image differ");
            if let Some(f) = &first {
                assert_eq!(f, &ba, "a later write differs from the first");
            }
            first = Some(ba);
        }
        let ExrChannels {
            width: bw,
            height: bh,
            channels: back,
        } = read_exr_channels(&a).unwrap();
        assert_eq!((bw, bh), (w as usize, h as usize));
        for (k, name) in ["R", "G", "B", "A"].iter().enumerate() {
            let want: Vec<f32> = img.rgba.iter().map(|p| p[k]).collect();
            assert!(back[*name] == want, "{name} changed on the round trip");
        }
        assert!(back["Z"]
            .iter()
            .zip(&img.depth)
            .all(|(x, y)| x.to_bits() == y.to_bits()));
        let frags: Vec<f32> = img.fragments.iter().map(|&c| c as f32).collect();
        assert!(back["fragments"] == frags && back["steps"].len() == n);
    }
}
