//! Named colormaps (linear RGB control points) for `transfer_function.preset`.

pub const NAMES: &[&str] = &["Cool to Warm", "Viridis", "Grayscale"];

/// `[s, r, g, b, a]` points; opacity ramps from 0 to 0.8 so low values stay transparent.
pub fn preset(name: &str) -> Option<Vec<[f64; 5]>> {
    let rgb: &[[f64; 4]] = match name {
        // ParaView's "Cool to Warm" (Moreland), sRGB control points converted to linear.
        "Cool to Warm" => &[
            [0.0, 0.0545, 0.0704, 0.5906],
            [0.5, 0.7454, 0.7454, 0.7454],
            [1.0, 0.5566, 0.0052, 0.0242],
        ],
        "Viridis" => &[
            [0.0, 0.0537, 0.0, 0.0793],
            [0.25, 0.0307, 0.0982, 0.2928],
            [0.5, 0.0238, 0.2793, 0.2569],
            [0.75, 0.2036, 0.5964, 0.0683],
            [1.0, 0.9604, 0.8069, 0.0152],
        ],
        "Grayscale" => &[[0.0, 0.0, 0.0, 0.0], [1.0, 1.0, 1.0, 1.0]],
        _ => return None,
    };
    Some(
        rgb.iter()
            .map(|p| [p[0], p[1], p[2], p[3], 0.8 * p[0]])
            .collect(),
    )
}
