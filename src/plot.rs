//! A minimal line plot as an image (no font: the caller documents axes and colours).
//! Used by `hdvpd plan` for cost against plan parameter, predicted and true.

use hdvpd_runtime::render::RgbImage;

pub const RED: [u8; 3] = [220, 40, 40];
pub const BLUE: [u8; 3] = [40, 80, 220];
const GREY: [u8; 3] = [200, 200, 200];
const BLACK: [u8; 3] = [0, 0, 0];

/// One series: points (x, y) joined in x order, drawn in `color`.
pub struct Series<'a> {
    pub points: &'a [(f64, f64)],
    pub color: [u8; 3],
}

struct Canvas {
    img: RgbImage,
}

impl Canvas {
    fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        let (w, h) = (self.img.width as i64, self.img.height as i64);
        if x >= 0 && y >= 0 && x < w && y < h {
            let i = 3 * (y * w + x) as usize;
            self.img.data[i..i + 3].copy_from_slice(&c);
        }
    }

    fn line(&mut self, a: (i64, i64), b: (i64, i64), c: [u8; 3]) {
        let steps = (b.0 - a.0).abs().max((b.1 - a.1).abs()).max(1);
        for s in 0..=steps {
            let t = s as f64 / steps as f64;
            let x = a.0 as f64 + t * (b.0 - a.0) as f64;
            let y = a.1 as f64 + t * (b.1 - a.1) as f64;
            for (dx, dy) in [(0, 0), (1, 0), (0, 1)] {
                self.put(x.round() as i64 + dx, y.round() as i64 + dy, c);
            }
        }
    }

    fn dot(&mut self, p: (i64, i64), c: [u8; 3]) {
        for dy in -3..=3 {
            for dx in -3..=3 {
                if dx * dx + dy * dy <= 10 {
                    self.put(p.0 + dx, p.1 + dy, c);
                }
            }
        }
    }
}

/// Plots the series on shared axes: x and y span the data (y from min(0, lowest)),
/// a grey line at every x of the first series and at y = 0, a black frame.
pub fn line_plot(width: usize, height: usize, series: &[Series<'_>]) -> RgbImage {
    let mut cv = Canvas {
        img: RgbImage {
            width,
            height,
            data: vec![255; width * height * 3],
        },
    };
    let all = series
        .iter()
        .flat_map(|s| s.points.iter())
        .filter(|p| p.0.is_finite() && p.1.is_finite());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, 0f64, f64::MIN);
    for &(x, y) in all {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if x0 > x1 {
        return cv.img;
    }
    if x1 - x0 < 1e-12 {
        x1 = x0 + 1.0;
    }
    if y1 - y0 < 1e-12 {
        y1 = y0 + 1.0;
    }
    let m = 24i64;
    let (w, h) = (width as i64, height as i64);
    let px = |x: f64| m + ((x - x0) / (x1 - x0) * (w - 2 * m) as f64).round() as i64;
    let py = |y: f64| h - m - ((y - y0) / (y1 - y0) * (h - 2 * m) as f64).round() as i64;
    if let Some(s) = series.first() {
        for &(x, _) in s.points {
            if x.is_finite() {
                cv.line((px(x), m), (px(x), h - m), GREY);
            }
        }
    }
    cv.line((m, py(0.0)), (w - m, py(0.0)), GREY);
    for (a, b) in [
        ((m, m), (w - m, m)),
        ((w - m, m), (w - m, h - m)),
        ((w - m, h - m), (m, h - m)),
        ((m, h - m), (m, m)),
    ] {
        cv.line(a, b, BLACK);
    }
    for s in series {
        let mut pts: Vec<(f64, f64)> = s
            .points
            .iter()
            .copied()
            .filter(|p| p.0.is_finite() && p.1.is_finite())
            .collect();
        pts.sort_by(|a, b| a.0.total_cmp(&b.0));
        for w2 in pts.windows(2) {
            cv.line(
                (px(w2[0].0), py(w2[0].1)),
                (px(w2[1].0), py(w2[1].1)),
                s.color,
            );
        }
        for &(x, y) in &pts {
            cv.dot((px(x), py(y)), s.color);
        }
    }
    cv.img
}
