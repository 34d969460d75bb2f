//! A tiny line-plot rasterizer: axes, series, numeric tick labels in a
//! built-in 3×5 digit font (the legend is by colour). Training's
//! `curves.png` and the audit's pictures draw with it.

use crate::viz::Picture;

pub const BLUE: [u8; 3] = [31, 100, 200];
pub const GREEN: [u8; 3] = [30, 150, 60];
pub const RED: [u8; 3] = [210, 40, 30];
pub const BLACK: [u8; 3] = [0, 0, 0];
pub const ORANGE: [u8; 3] = [240, 150, 0];
pub const PURPLE: [u8; 3] = [140, 50, 170];
pub const LIGHT: [[u8; 3]; 3] = [[140, 180, 240], [140, 210, 150], [240, 150, 140]];

/// One line of points `(x, y)`.
pub struct Series {
    pub colour: [u8; 3],
    pub points: Vec<(f64, f64)>,
}

/// 3×5 glyphs of `0-9 . - e %` (rows top to bottom, 3 bits each).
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
        '.' => [0, 0, 0, 0, 2],
        '-' => [0, 0, 7, 0, 0],
        'e' => [0, 7, 7, 4, 7],
        _ => return None,
    })
}

fn number(v: f64) -> String {
    if v == 0.0 {
        "0".into()
    } else if (0.01..10000.0).contains(&v.abs()) {
        let s = format!("{v:.3}");
        let s = s.trim_end_matches('0').trim_end_matches('.');
        s.chars().take(6).collect()
    } else {
        format!("{v:.1e}")
    }
}

/// An RGB canvas with clipping.
pub(crate) struct Canvas {
    pub(crate) pic: Picture,
}

impl Canvas {
    pub(crate) fn new(height: usize, width: usize) -> Self {
        Canvas {
            pic: Picture {
                height,
                width,
                rgb: vec![255; height * width * 3],
            },
        }
    }

    fn set(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.pic.width && (y as usize) < self.pic.height {
            let i = (y as usize * self.pic.width + x as usize) * 3;
            self.pic.rgb[i..i + 3].copy_from_slice(&c);
        }
    }

    /// Bresenham line, 2 px thick.
    fn line(&mut self, (x0, y0): (i64, i64), (x1, y1): (i64, i64), c: [u8; 3]) {
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let (mut x, mut y, mut err) = (x0, y0, dx + dy);
        loop {
            self.set(x, y, c);
            self.set(x, y + 1, c);
            if x == x1 && y == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    /// Text at (x, y) top-left, glyphs scaled ×2.
    fn text(&mut self, x: i64, y: i64, s: &str, c: [u8; 3]) {
        for (i, ch) in s.chars().enumerate() {
            let Some(g) = glyph(ch) else { continue };
            for (r, bits) in g.iter().enumerate() {
                for col in 0..3 {
                    if bits >> (2 - col) & 1 == 1 {
                        for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                            self.set(x + i as i64 * 8 + col * 2 + dx, y + r as i64 * 2 + dy, c);
                        }
                    }
                }
            }
        }
    }
}

#[allow(clippy::too_many_arguments)]
/// Draws `series` into the panel at (`left`, `top`) of size `w × h`.
pub(crate) fn panel(
    canvas: &mut Canvas,
    left: i64,
    top: i64,
    w: i64,
    h: i64,
    series: &[Series],
    log_y: bool,
    y_range: Option<(f64, f64)>,
) {
    let tf = |y: f64| if log_y { y.max(1e-12).log10() } else { y };
    let pts = || {
        series
            .iter()
            .flat_map(|s| s.points.iter())
            .filter(|p| p.0.is_finite() && p.1.is_finite() && (!log_y || p.1 > 0.0))
    };
    let (mut x0, mut x1) = (f64::INFINITY, f64::NEG_INFINITY);
    let (mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY);
    for &(x, y) in pts() {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(tf(y));
        y1 = y1.max(tf(y));
    }
    if let Some((a, b)) = y_range {
        (y0, y1) = (tf(a), tf(b));
    }
    let (ml, mb) = (60, 20); // margins for the labels
    let (pl, pt, pw, ph) = (left + ml, top + 6, w - ml - 8, h - mb - 6);
    for x in pl..=pl + pw {
        canvas.set(x, pt + ph, BLACK);
        canvas.set(x, pt, [200, 200, 200]);
    }
    for y in pt..=pt + ph {
        canvas.set(pl, y, BLACK);
        canvas.set(pl + pw, y, [200, 200, 200]);
    }
    if !(x0.is_finite() && y0.is_finite()) {
        return;
    }
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    if y1 <= y0 {
        y1 = y0
            + if log_y {
                0.1
            } else {
                1e-3_f64.max(y0.abs() * 0.1)
            };
        y0 -= if log_y {
            0.1
        } else {
            1e-3_f64.max(y0.abs() * 0.1)
        };
    }
    let label = |v: f64| number(if log_y { 10f64.powf(v) } else { v });
    canvas.text(left + 2, pt, &label(y1), BLACK);
    canvas.text(left + 2, pt + ph - 10, &label(y0), BLACK);
    canvas.text(pl, pt + ph + 6, &number(x0), BLACK);
    let xl = number(x1);
    canvas.text(pl + pw - 8 * xl.len() as i64, pt + ph + 6, &xl, BLACK);
    let px = |x: f64| pl + ((x - x0) / (x1 - x0) * pw as f64).round() as i64;
    let py = |y: f64| pt + ph - ((tf(y).clamp(y0, y1) - y0) / (y1 - y0) * ph as f64).round() as i64;
    for s in series {
        let mut prev: Option<(i64, i64)> = None;
        for &(x, y) in &s.points {
            if !(x.is_finite() && y.is_finite()) || (log_y && y <= 0.0) {
                prev = None;
                continue;
            }
            let p = (px(x), py(y));
            match prev {
                Some(q) => canvas.line(q, p, s.colour),
                None => canvas.set(p.0, p.1, s.colour),
            }
            prev = Some(p);
        }
    }
}

/// One panel of `series` on a `width × height` white picture (log y if
/// `log_y`), axes with the range's end values as tick labels.
pub fn plot(width: usize, height: usize, series: &[Series], log_y: bool) -> Picture {
    let mut canvas = Canvas::new(height, width);
    panel(
        &mut canvas,
        0,
        0,
        width as i64,
        height as i64,
        series,
        log_y,
        None,
    );
    canvas.pic
}
