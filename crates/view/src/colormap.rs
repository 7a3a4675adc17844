//! ParaView colormap JSON (the format of ParaView's "Export/Import color map" and its preset
//! files): `[{"Name": …, "ColorSpace": …, "RGBPoints": [x, r, g, b, …], "Points": [x, o, mid,
//! sharp, …]}]`. Imported as transfer-function points over the RGB points' range; exported
//! with the colour and opacity at every point.

use serde_json::{json, Value};
use std::path::Path;

/// Most control points read from one file (a bound on what a file can make us allocate).
pub const MAX_POINTS: usize = 100_000;

#[derive(Debug, thiserror::Error)]
#[error("{path}: {message}")]
pub struct ColormapError {
    pub path: String,
    pub message: String,
}

/// `(s, value…)` tuples of `width` numbers from `v[key]`, checked.
fn tuples(obj: &Value, key: &str, width: usize) -> Result<Option<Vec<Vec<f64>>>, String> {
    let Some(a) = obj.get(key) else {
        return Ok(None);
    };
    let a = a.as_array().ok_or(format!("`{key}` is not an array"))?;
    if a.len() % width != 0 || a.is_empty() {
        return Err(format!(
            "`{key}` has {} numbers, not a positive multiple of {width}",
            a.len()
        ));
    }
    if a.len() / width > MAX_POINTS {
        return Err(format!("`{key}` has more than {MAX_POINTS} points"));
    }
    let mut out = Vec::with_capacity(a.len() / width);
    for c in a.chunks(width) {
        let t: Option<Vec<f64>> = c
            .iter()
            .map(|x| x.as_f64().filter(|x| x.is_finite()))
            .collect();
        out.push(t.ok_or(format!("`{key}` holds a value that is not a finite number"))?);
    }
    if out.windows(2).any(|w| w[1][0] < w[0][0]) {
        return Err(format!("`{key}` positions are not increasing"));
    }
    Ok(Some(out))
}

/// Piecewise-linear value `k` of `pts` at `x` (clamped at the ends).
fn at(pts: &[Vec<f64>], x: f64, k: usize) -> f64 {
    if x <= pts[0][0] {
        return pts[0][k];
    }
    for w in pts.windows(2) {
        if x <= w[1][0] {
            let d = w[1][0] - w[0][0];
            let t = if d > 0.0 { (x - w[0][0]) / d } else { 1.0 };
            return w[0][k] + (w[1][k] - w[0][k]) * t;
        }
    }
    pts[pts.len() - 1][k]
}

/// Reads the first colormap of a ParaView JSON file: the transfer-function points (colour
/// from `RGBPoints`, interpolated in RGB whatever `ColorSpace` says; opacity from `Points`, a
/// ramp 0 → 1 when there are none) and the range of the RGB points.
pub fn import(text: &str, path: &Path) -> Result<(Vec<[f64; 5]>, [f64; 2]), ColormapError> {
    let err = |message: String| ColormapError {
        path: path.display().to_string(),
        message,
    };
    let v: Value = serde_json::from_str(text).map_err(|e| err(format!("not JSON: {e}")))?;
    let obj = match &v {
        Value::Array(a) => a
            .iter()
            .find(|o| o.get("RGBPoints").is_some())
            .ok_or_else(|| err("no colormap with `RGBPoints`".into()))?,
        Value::Object(_) => &v,
        _ => return Err(err("expected a list of colormaps or one colormap".into())),
    };
    let rgb = tuples(obj, "RGBPoints", 4)
        .map_err(&err)?
        .ok_or_else(|| err("no `RGBPoints`".into()))?;
    let lo = rgb[0][0];
    let hi = rgb[rgb.len() - 1][0];
    let opacity = tuples(obj, "Points", 4)
        .map_err(&err)?
        .unwrap_or_else(|| vec![vec![lo, 0.0, 0.5, 0.0], vec![hi, 1.0, 0.5, 0.0]]);
    let mut xs: Vec<f64> = rgb
        .iter()
        .chain(&opacity)
        .map(|p| p[0])
        .filter(|x| (lo..=hi).contains(x))
        .collect();
    xs.sort_by(f64::total_cmp);
    xs.dedup();
    let w = hi - lo;
    let points = xs
        .iter()
        .map(|&x| {
            let s = if w > 0.0 { (x - lo) / w } else { 0.0 };
            let c = |k| at(&rgb, x, k).clamp(0.0, 1.0);
            [s, c(1), c(2), c(3), at(&opacity, x, 1).clamp(0.0, 1.0)]
        })
        .collect();
    let range = if w > 0.0 {
        [lo, hi]
    } else {
        [lo - 0.5, lo + 0.5]
    };
    Ok((points, range))
}

/// The transfer function as a ParaView colormap JSON (one colormap named `name`).
pub fn export(points: &[[f64; 5]], range: [f64; 2], name: &str) -> String {
    let x = |s: f64| range[0] + s * (range[1] - range[0]);
    let rgb: Vec<f64> = points
        .iter()
        .flat_map(|p| [x(p[0]), p[1], p[2], p[3]])
        .collect();
    let op: Vec<f64> = points
        .iter()
        .flat_map(|p| [x(p[0]), p[4], 0.5, 0.0])
        .collect();
    let v = json!([{
        "Name": name,
        "ColorSpace": "RGB",
        "RGBPoints": rgb,
        "Points": op,
    }]);
    serde_json::to_string_pretty(&v).expect("numbers serialise")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_paraview_map_imports_over_its_range() {
        // Two colour points over [10, 20] and an opacity step in the middle (values by hand).
        let text = r#"[{"Name": "t", "ColorSpace": "Diverging",
            "RGBPoints": [10, 0, 0, 1, 20, 1, 0, 0],
            "Points": [10, 0, 0.5, 0, 15, 0.2, 0.5, 0, 20, 1, 0.5, 0]}]"#;
        let (p, r) = import(text, "m.json".as_ref()).unwrap();
        assert_eq!(r, [10.0, 20.0]);
        assert_eq!(
            p,
            vec![
                [0.0, 0.0, 0.0, 1.0, 0.0],
                [0.5, 0.5, 0.0, 0.5, 0.2],
                [1.0, 1.0, 0.0, 0.0, 1.0]
            ]
        );
    }

    #[test]
    fn export_then_import_is_the_same_function() {
        let pts = vec![
            [0.0, 0.1, 0.2, 0.3, 0.0],
            [0.25, 1.0, 0.5, 0.0, 0.5],
            [1.0, 0.0, 1.0, 0.0, 1.0],
        ];
        let text = export(&pts, [-2.0, 6.0], "x");
        let (back, r) = import(&text, "x.json".as_ref()).unwrap();
        assert_eq!(r, [-2.0, 6.0]);
        assert_eq!(back.len(), 3);
        for (a, b) in back.iter().zip(&pts) {
            for k in 0..5 {
                // s goes through x = -2 + 8 s and back: exact for these binary fractions.
                assert_eq!(a[k], b[k], "{back:?}");
            }
        }
    }

    #[test]
    fn bad_files_are_refused_with_the_reason() {
        for (text, want) in [
            ("{", "not JSON"),
            ("[]", "no colormap"),
            (r#"{"RGBPoints": [0, 1, 1]}"#, "multiple of 4"),
            (
                r#"{"RGBPoints": [1, 0, 0, 0, 0, 1, 1, 1]}"#,
                "not increasing",
            ),
            (r#"{"RGBPoints": [0, 0, 0, "a"]}"#, "finite number"),
        ] {
            let e = import(text, "c.json".as_ref()).unwrap_err().to_string();
            assert!(e.contains(want) && e.contains("c.json"), "{text}: {e}");
        }
    }
}
