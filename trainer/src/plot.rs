//! Training curve as a PNG, drawn by hand (no plotting dependency for one chart):
//! MSE per optimizer step on a log axis, reconstructions (the two input timesteps) in
//! blue and predicted timesteps in red, each as a 20-step moving average over the raw
//! values in light colours. Decade grid lines are labelled with a 3×5 pixel font.
//! [`object_motion_curves`]: the object particles' error over their true displacement
//! per step (`object_motion` of labelled logs) on a linear axis, 1 = left in place.

use std::path::Path;

use hdvpd_runtime::render::RgbImage;

use crate::error::{Result, TrainError};

const W: usize = 900;
const H: usize = 420;
const LEFT: usize = 48;
const RIGHT: usize = 12;
const TOP: usize = 12;
const BOTTOM: usize = 28;

/// 3×5 glyphs, rows top to bottom, 3 bits each (MSB = left).
fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '-' => [0, 0, 7, 0, 0],
        'e' => [0, 7, 7, 4, 7],
        '.' => [0, 0, 0, 0, 2],
        _ => return None,
    })
}

struct Canvas {
    data: Vec<u8>,
}

impl Canvas {
    fn blank() -> Self {
        Canvas {
            data: vec![255; W * H * 3],
        }
    }

    /// The chart's frame both charts share: the y and x axis lines and the first and
    /// last step under the x axis.
    fn frame(&mut self, s0: f64, s1: f64) {
        let (x_min, x_max) = (LEFT as f64, (W - RIGHT) as f64);
        let (y_min, y_max) = (TOP as f64, (H - BOTTOM) as f64);
        self.line((x_min, y_min), (x_min, y_max), [60; 3]);
        self.line((x_min, y_max), (x_max, y_max), [60; 3]);
        let y = (H - BOTTOM + 8) as i64;
        self.text(LEFT as i64, y, &format!("{}", s0 as u64));
        let last = format!("{}", s1 as u64);
        self.text((W - RIGHT) as i64 - 8 * last.len() as i64, y, &last);
    }

    fn write_png(self, output: &Path) -> Result<()> {
        let img = RgbImage {
            width: W,
            height: H,
            data: self.data,
        };
        img.write_png(output).map_err(|e| TrainError::File {
            path: output.display().to_string(),
            reason: e.to_string(),
        })
    }

    fn set(&mut self, x: i64, y: i64, rgb: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < W && (y as usize) < H {
            let i = (y as usize * W + x as usize) * 3;
            self.data[i..i + 3].copy_from_slice(&rgb);
        }
    }

    fn line(&mut self, (x0, y0): (f64, f64), (x1, y1): (f64, f64), rgb: [u8; 3]) {
        let n = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
        for k in 0..=n {
            let t = k as f64 / n as f64;
            let x = x0 + t * (x1 - x0);
            let y = y0 + t * (y1 - y0);
            self.set(x.round() as i64, y.round() as i64, rgb);
        }
    }

    /// Text with its top-left corner at (x, y), 2× scaled glyphs.
    fn text(&mut self, x: i64, y: i64, s: &str) {
        for (k, c) in s.chars().enumerate() {
            let Some(g) = glyph(c) else { continue };
            for (r, bits) in g.iter().enumerate() {
                for col in 0..3 {
                    if bits >> (2 - col) & 1 == 1 {
                        for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                            let px = x + (k as i64) * 8 + 2 * col as i64 + dx;
                            self.set(px, y + 2 * r as i64 + dy, [60, 60, 60]);
                        }
                    }
                }
            }
        }
    }
}

fn moving_average(v: &[f64], window: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(v.len());
    let mut sum = 0.0;
    for i in 0..v.len() {
        sum += v[i];
        if i >= window {
            sum -= v[i - window];
        }
        out.push(sum / (i + 1).min(window) as f64);
    }
    out
}

/// The non-empty lines of a JSONL log, parsed: (1-based line number, value).
fn read_jsonl(path: &Path) -> Result<Vec<(usize, serde_json::Value)>> {
    let text = hdvpd_runtime::limits::read_text(path, hdvpd_runtime::limits::MAX_LOG_FILE_BYTES)
        .map_err(|e| TrainError::File {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, line)| {
            let v = serde_json::from_str(line).map_err(|e| TrainError::File {
                path: path.display().to_string(),
                reason: format!("line {}: {e}", i + 1),
            })?;
            Ok((i + 1, v))
        })
        .collect()
}

/// Per logged step: (step, mean MSE of the inputs, mean MSE of the predictions).
fn read_log(path: &Path) -> Result<Vec<(f64, f64, Option<f64>)>> {
    let mut rows = Vec::new();
    for (line, v) in read_jsonl(path)? {
        let bad = |what: &str| TrainError::File {
            path: path.display().to_string(),
            reason: format!("line {line}: {what}"),
        };
        let step = v["step"].as_f64().ok_or_else(|| bad("no `step`"))?;
        let per: Vec<f64> = v["per_step"]
            .as_array()
            .ok_or_else(|| bad("no `per_step`"))?
            .iter()
            .filter_map(|x| x.as_f64())
            .collect();
        if per.len() < 2 {
            return Err(bad("`per_step` has fewer than 2 entries"));
        }
        let rec = (per[0] + per[1]) / 2.0;
        let pred = (per.len() > 2).then(|| per[2..].iter().sum::<f64>() / (per.len() - 2) as f64);
        rows.push((step, rec, pred));
    }
    if rows.is_empty() {
        return Err(TrainError::File {
            path: path.display().to_string(),
            reason: "the log has no steps".into(),
        });
    }
    Ok(rows)
}

/// Draws the curve of the JSONL log `log` (see `train::StepLog`) into `output`.
pub fn training_curve(log: &Path, output: &Path) -> Result<()> {
    training_curves(&[log], output)
}

/// Colours (raw, moving average) of reconstructions and predictions, per log: blue /
/// red for the first, green / orange for the second, grey / black for the rest.
const PALETTE: [[[u8; 3]; 4]; 3] = [
    [
        [190, 205, 240],
        [30, 80, 200],
        [245, 195, 190],
        [200, 40, 30],
    ],
    [
        [190, 235, 200],
        [20, 150, 60],
        [250, 220, 170],
        [230, 130, 0],
    ],
    [
        [215, 215, 215],
        [40, 40, 40],
        [215, 215, 215],
        [110, 110, 110],
    ],
];

/// The step axis of several runs (rows sorted by step, none empty): from the first
/// step of any to the last of any, at least one step wide.
fn step_span<T>(runs: &[Vec<T>], step: impl Fn(&T) -> f64) -> (f64, f64) {
    let first = runs
        .iter()
        .map(|r| step(&r[0]))
        .fold(f64::INFINITY, f64::min);
    let last = runs
        .iter()
        .map(|r| step(&r[r.len() - 1]))
        .fold(f64::NEG_INFINITY, f64::max);
    (first, last.max(first + 1.0))
}

/// Draws the curves of several logs on one set of axes (e.g. two engines on one run).
pub fn training_curves(logs: &[&Path], output: &Path) -> Result<()> {
    let runs: Vec<Vec<(f64, f64, Option<f64>)>> =
        logs.iter().map(|l| read_log(l)).collect::<Result<_>>()?;
    if runs.is_empty() {
        return Err(TrainError::File {
            path: output.display().to_string(),
            reason: "no log to plot".into(),
        });
    }
    let all = runs
        .iter()
        .flatten()
        .flat_map(|r| [Some(r.1), r.2])
        .flatten()
        .filter(|v| *v > 0.0);
    let (lo, hi) = all.fold((f64::INFINITY, 0.0f64), |(a, b), v| (a.min(v), b.max(v)));
    let (dlo, dhi) = (
        lo.log10().floor(),
        hi.log10().ceil().max(lo.log10().floor() + 1.0),
    );
    let (s0, s1) = step_span(&runs, |r| r.0);
    let px = |s: f64| LEFT as f64 + (s - s0) / (s1 - s0) * (W - LEFT - RIGHT) as f64;
    let py = |v: f64| {
        let t = (v.max(1e-12).log10() - dlo) / (dhi - dlo);
        TOP as f64 + (1.0 - t) * (H - TOP - BOTTOM) as f64
    };
    let mut c = Canvas::blank();
    let (x_min, x_max) = (LEFT as f64, (W - RIGHT) as f64);
    // Decade and in-decade grid lines, decade labels.
    let mut d = dlo;
    while d <= dhi {
        for m in 1..10 {
            let v = 10f64.powf(d) * m as f64;
            if v.log10() > dhi + 1e-9 {
                break;
            }
            let shade = if m == 1 { 190 } else { 235 };
            c.line((x_min, py(v)), (x_max, py(v)), [shade; 3]);
        }
        c.text(2, py(10f64.powf(d)) as i64 - 5, &format!("1e{}", d as i64));
        d += 1.0;
    }
    c.frame(s0, s1);
    let series = |c: &mut Canvas, v: &[(f64, f64)], raw: [u8; 3], avg: [u8; 3]| {
        let vals: Vec<f64> = v.iter().map(|p| p.1).collect();
        let smooth = moving_average(&vals, 20);
        for w in v.windows(2) {
            c.line((px(w[0].0), py(w[0].1)), (px(w[1].0), py(w[1].1)), raw);
        }
        for (i, w) in smooth.windows(2).enumerate() {
            c.line((px(v[i].0), py(w[0])), (px(v[i + 1].0), py(w[1])), avg);
        }
    };
    for (i, rows) in runs.iter().enumerate() {
        let [rec_raw, rec_avg, pred_raw, pred_avg] = PALETTE[i.min(PALETTE.len() - 1)];
        let rec_pts: Vec<(f64, f64)> = rows.iter().map(|r| (r.0, r.1)).collect();
        let pred_pts: Vec<(f64, f64)> = rows.iter().filter_map(|r| r.2.map(|p| (r.0, p))).collect();
        series(&mut c, &rec_pts, rec_raw, rec_avg);
        series(&mut c, &pred_pts, pred_raw, pred_avg);
    }
    c.write_png(output)
}

/// Per logged step with `object_motion`: (step, error, displacement).
fn read_object_motion(path: &Path) -> Result<Vec<(f64, f64, f64)>> {
    let mut rows = Vec::new();
    for (_, v) in read_jsonl(path)? {
        let m = &v["object_motion"];
        if let (Some(step), Some(e), Some(d)) = (
            v["step"].as_f64(),
            m["error"].as_f64(),
            m["displacement"].as_f64(),
        ) {
            rows.push((step, e, d));
        }
    }
    if rows.is_empty() {
        return Err(TrainError::File {
            path: path.display().to_string(),
            reason: "no step with `object_motion` (a run on labelled episodes logs it)".into(),
        });
    }
    Ok(rows)
}

/// The object particles' RMS error over their RMS true displacement per step, for
/// several logs on one linear axis from 0 to 2 (1 = left in place, 0 = the true
/// motion): the raw ratio light, the ratio of 50-step moving sums dark; colours as in
/// [`training_curves`]' predictions (red, orange, grey).
pub fn object_motion_curves(logs: &[&Path], output: &Path) -> Result<()> {
    let runs: Vec<Vec<(f64, f64, f64)>> = logs
        .iter()
        .map(|l| read_object_motion(l))
        .collect::<Result<_>>()?;
    if runs.is_empty() {
        return Err(TrainError::File {
            path: output.display().to_string(),
            reason: "no log to plot".into(),
        });
    }
    let (s0, s1) = step_span(&runs, |r| r.0);
    let top = 2.0;
    let px = |s: f64| LEFT as f64 + (s - s0) / (s1 - s0) * (W - LEFT - RIGHT) as f64;
    let py = |v: f64| TOP as f64 + (1.0 - v.clamp(0.0, top) / top) * (H - TOP - BOTTOM) as f64;
    let mut c = Canvas::blank();
    let (x_min, x_max) = (LEFT as f64, (W - RIGHT) as f64);
    for q in 0..=8 {
        let v = q as f64 * 0.25;
        let shade = if q == 4 {
            120
        } else if q % 2 == 0 {
            200
        } else {
            235
        };
        c.line((x_min, py(v)), (x_max, py(v)), [shade; 3]);
        if q % 2 == 0 {
            c.text(2, py(v) as i64 - 2, &format!("{v:.1}"));
        }
    }
    c.frame(s0, s1);
    for (i, rows) in runs.iter().enumerate() {
        let [_, _, raw, avg] = PALETTE[i.min(PALETTE.len() - 1)];
        let ratio = |e: f64, d: f64| if d > 0.0 { e / d } else { 1.0 };
        for w in rows.windows(2) {
            let (a, b) = (ratio(w[0].1, w[0].2), ratio(w[1].1, w[1].2));
            c.line((px(w[0].0), py(a)), (px(w[1].0), py(b)), raw);
        }
        let errors: Vec<f64> = rows.iter().map(|r| r.1).collect();
        let displacements: Vec<f64> = rows.iter().map(|r| r.2).collect();
        let (e, d) = (
            moving_average(&errors, 50),
            moving_average(&displacements, 50),
        );
        for k in 1..rows.len() {
            let (a, b) = (ratio(e[k - 1], d[k - 1]), ratio(e[k], d[k]));
            c.line((px(rows[k - 1].0), py(a)), (px(rows[k].0), py(b)), avg);
        }
    }
    c.write_png(output)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn object_motion_curve_from_a_labelled_log() {
        let dir = std::env::temp_dir().join(format!("hdvpd-plot-om-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let log = dir.join("run.jsonl");
        // The ratio falls from 1 to 0.5 over 60 steps; one step without labels.
        let mut lines: Vec<String> = (1..=60)
            .map(|s| {
                let e = 0.02 * (1.0 - s as f64 / 120.0);
                format!(
                    r#"{{"step":{s},"per_step":[0.1,0.1],"object_motion":{{"error":{e},"displacement":0.02,"background":0.001}}}}"#
                )
            })
            .collect();
        lines.push(r#"{"step":61,"per_step":[0.1,0.1]}"#.into());
        std::fs::write(&log, lines.join("\n")).unwrap();
        assert_eq!(read_object_motion(&log).unwrap().len(), 60);
        let png = dir.join("motion.png");
        object_motion_curves(&[&log], &png).unwrap();
        let img = RgbImage::read_png(&png).unwrap();
        // The smoothed curve ends at the ratio of the last 50 steps' sums (0.70),
        // drawn between the 0.5 and 1.0 grid lines.
        let column = (W - RIGHT - 1) * 3;
        let rows_with_red: Vec<usize> = (0..H)
            .filter(|&y| img.data[y * W * 3 + column..][..3] == [200, 40, 30])
            .collect();
        let y_of = |v: f64| TOP as f64 + (1.0 - v / 2.0) * (H - TOP - BOTTOM) as f64;
        assert!(!rows_with_red.is_empty());
        assert!(rows_with_red
            .iter()
            .all(|&y| (y as f64) > y_of(1.0) && (y as f64) < y_of(0.5)));
        // A second log (the ratio constant at 1.2) in the second colour.
        let other = dir.join("other.jsonl");
        let flat: Vec<String> = (1..=60)
            .map(|s| {
                format!(
                    r#"{{"step":{s},"per_step":[0.1,0.1],"object_motion":{{"error":0.024,"displacement":0.02,"background":0.001}}}}"#
                )
            })
            .collect();
        std::fs::write(&other, flat.join("\n")).unwrap();
        object_motion_curves(&[&log, &other], &png).unwrap();
        let img = RgbImage::read_png(&png).unwrap();
        let has = |rgb: [u8; 3]| img.data.chunks(3).any(|p| p == rgb);
        assert!(has([200, 40, 30]) && has([230, 130, 0]));
        std::fs::write(&log, "{\"step\": 1, \"per_step\": [0.1, 0.1]}\n").unwrap();
        assert!(object_motion_curves(&[&log], &png)
            .unwrap_err()
            .to_string()
            .contains("object_motion"));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn moving_average_of_a_ramp() {
        let v: Vec<f64> = (0..5).map(|i| i as f64).collect();
        assert_eq!(moving_average(&v, 2), vec![0.0, 0.5, 1.5, 2.5, 3.5]);
    }

    #[test]
    fn curve_from_a_log_and_errors_for_bad_logs() {
        let dir = std::env::temp_dir().join(format!("hdvpd-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let log = dir.join("run.jsonl");
        let lines: Vec<String> = (1..=50)
            .map(|s| {
                let r = 0.1 / s as f64;
                format!(
                    r#"{{"step":{s},"loss":{r},"per_step":[{r},{r},{},{}]}}"#,
                    2.0 * r,
                    3.0 * r
                )
            })
            .collect();
        std::fs::write(&log, lines.join("\n")).unwrap();
        let png = dir.join("curve.png");
        training_curve(&log, &png).unwrap();
        let img = RgbImage::read_png(&png).unwrap();
        assert_eq!((img.width, img.height), (W, H));
        // Both series were drawn.
        let has = |rgb: [u8; 3]| img.data.chunks(3).any(|p| p == rgb);
        assert!(has([30, 80, 200]) && has([200, 40, 30]));
        // Two logs on one chart: the second's colours appear too.
        training_curves(&[&log, &log], &png).unwrap();
        let img = RgbImage::read_png(&png).unwrap();
        let has = |rgb: [u8; 3]| img.data.chunks(3).any(|p| p == rgb);
        assert!(has([20, 150, 60]) && has([230, 130, 0]));
        assert!(training_curves(&[], &png).is_err());
        std::fs::write(&log, "{\"step\": 1}\n").unwrap();
        assert!(training_curve(&log, &png)
            .unwrap_err()
            .to_string()
            .contains("per_step"));
        std::fs::write(&log, "").unwrap();
        assert!(training_curve(&log, &png).is_err());
        std::fs::remove_dir_all(&dir).ok();
    }
}
