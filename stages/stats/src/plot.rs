//! The dataset report's PNG plots, drawn on a small RGB canvas: bar charts (grouped
//! series, for counts, α and histograms) and 3×3 heat maps (placement coverage). Text is
//! the public-domain 8×8 bitmap font of `font8x8`; the PNG is written by `png`
//! deterministically (no time chunk), so reruns give identical files.

use std::path::Path;

use font8x8::legacy::BASIC_LEGACY;

pub type Rgb = [u8; 3];

pub const WHITE: Rgb = [255, 255, 255];
pub const BLACK: Rgb = [20, 20, 20];
pub const GRID: Rgb = [220, 220, 220];
/// Series colours: human, robot, then more.
pub const PALETTE: [Rgb; 4] = [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40]];

pub struct Canvas {
    pub w: usize,
    pub h: usize,
    px: Vec<u8>,
}

impl Canvas {
    pub fn new(w: usize, h: usize) -> Canvas {
        Canvas {
            w,
            h,
            px: vec![255; w * h * 3],
        }
    }

    pub fn rect(&mut self, x0: i64, y0: i64, w: i64, h: i64, c: Rgb) {
        let (xa, xb) = (x0.max(0) as usize, ((x0 + w).max(0) as usize).min(self.w));
        let (ya, yb) = (y0.max(0) as usize, ((y0 + h).max(0) as usize).min(self.h));
        for y in ya..yb {
            for x in xa..xb {
                self.px[(y * self.w + x) * 3..][..3].copy_from_slice(&c);
            }
        }
    }

    /// Text at `scale` (8·scale pixels per glyph); non-ASCII shows as `?`.
    pub fn text(&mut self, x: i64, y: i64, s: &str, scale: i64, c: Rgb) {
        for (i, ch) in s.chars().enumerate() {
            let g = BASIC_LEGACY[if ch.is_ascii() {
                ch as usize
            } else {
                b'?' as usize
            }];
            for (row, bits) in g.iter().enumerate() {
                for col in 0..8 {
                    if bits >> col & 1 == 1 {
                        self.rect(
                            x + (i as i64 * 8 + col) * scale,
                            y + row as i64 * scale,
                            scale,
                            scale,
                            c,
                        );
                    }
                }
            }
        }
    }

    pub fn text_width(s: &str, scale: i64) -> i64 {
        s.chars().count() as i64 * 8 * scale
    }

    pub fn save_png(&self, path: &Path) -> Result<(), String> {
        let err = |e: &dyn std::fmt::Display| format!("{}: {e}", path.display());
        let f = std::fs::File::create(path).map_err(|e| err(&e))?;
        let mut enc = png::Encoder::new(std::io::BufWriter::new(f), self.w as u32, self.h as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        // Flat-colour plots: the fast deflate is a few times quicker and the files grow
        // by little (stats spent ~5 % of a 2,000-episode reduce in the default one).
        enc.set_compression(png::Compression::Fast);
        let mut w = enc.write_header().map_err(|e| err(&e))?;
        w.write_image_data(&self.px).map_err(|e| err(&e))?;
        w.finish().map_err(|e| err(&e))
    }
}

/// A short number for axis labels.
fn short(v: f64) -> String {
    if (v == v.trunc() && v.abs() < 1e6) || v.abs() >= 100.0 {
        format!("{v:.0}")
    } else if v.abs() >= 1.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.2}")
    }
}

/// A grouped bar chart: one group per category, one bar per series; `hline` draws a
/// reference value (e.g. the α in use) across the plot.
pub fn bar_chart(
    title: &str,
    categories: &[String],
    series: &[(String, Vec<f64>)],
    hline: Option<(f64, &str)>,
) -> Canvas {
    let (w, h) = (960usize, 480usize);
    let mut c = Canvas::new(w, h);
    let (left, right, top, bottom) = (70i64, 20i64, 50i64, 90i64);
    let (pw, ph) = (w as i64 - left - right, h as i64 - top - bottom);
    c.text(left, 16, title, 2, BLACK);
    let mut vmax = series
        .iter()
        .flat_map(|(_, v)| v.iter().copied())
        .chain(hline.map(|(v, _)| v))
        .filter(|v| v.is_finite())
        .fold(0.0f64, f64::max);
    if vmax <= 0.0 {
        vmax = 1.0;
    }
    let y_of = |v: f64| top + ph - ((v / vmax).clamp(0.0, 1.0) * ph as f64).round() as i64;
    for k in 0..=4 {
        let v = vmax * k as f64 / 4.0;
        let y = y_of(v);
        c.rect(left, y, pw, 1, GRID);
        let s = short(v);
        c.text(left - 6 - Canvas::text_width(&s, 1), y - 4, &s, 1, BLACK);
    }
    let n = categories.len().max(1) as i64;
    let gw = pw / n;
    let ns = series.len().max(1) as i64;
    let bw = ((gw - 8) / ns).max(1);
    for (ci, cat) in categories.iter().enumerate() {
        let gx = left + ci as i64 * gw + 4;
        for (si, (_, vals)) in series.iter().enumerate() {
            let v = vals.get(ci).copied().unwrap_or(0.0);
            if !v.is_finite() || v <= 0.0 {
                continue;
            }
            let y = y_of(v);
            c.rect(
                gx + si as i64 * bw,
                y,
                bw - 1,
                top + ph - y,
                PALETTE[si % 4],
            );
        }
        // Category labels: every one if they fit, else every k-th.
        let every = ((Canvas::text_width("0000000000", 1) * n) / pw).max(1) as usize;
        if ci % every == 0 {
            let max_chars = ((gw * every as i64) / 8).max(1) as usize;
            let label: String = cat.chars().take(max_chars).collect();
            c.text(gx, top + ph + 8, &label, 1, BLACK);
        }
    }
    c.rect(left, top + ph, pw, 1, BLACK);
    c.rect(left, top, 1, ph, BLACK);
    if let Some((v, label)) = hline {
        let y = y_of(v);
        c.rect(left, y, pw, 2, PALETTE[3]);
        c.text(
            left + pw - Canvas::text_width(label, 1),
            y - 12,
            label,
            1,
            PALETTE[3],
        );
    }
    // Legend.
    let mut x = left;
    for (si, (name, _)) in series.iter().enumerate() {
        c.rect(x, h as i64 - 30, 14, 14, PALETTE[si % 4]);
        c.text(x + 20, h as i64 - 27, name, 1, BLACK);
        x += 40 + Canvas::text_width(name, 1);
    }
    c
}

/// A 3×3 heat map of counts (row-major cells 0–8), each cell labelled with its count.
pub fn grid3(title: &str, cells: &[u64; 9]) -> Canvas {
    let (w, h) = (420usize, 460usize);
    let mut c = Canvas::new(w, h);
    c.text(20, 16, title, 2, BLACK);
    let max = cells.iter().copied().max().unwrap_or(0).max(1) as f64;
    let (x0, y0, cell) = (30i64, 60i64, 120i64);
    for (i, &n) in cells.iter().enumerate() {
        let (r, col) = ((i / 3) as i64, (i % 3) as i64);
        let t = n as f64 / max;
        let shade = |a: u8, b: u8| (a as f64 + (b as f64 - a as f64) * t).round() as u8;
        let fill = [shade(240, 8), shade(244, 48), shade(250, 107)];
        c.rect(x0 + col * cell, y0 + r * cell, cell - 4, cell - 4, fill);
        let s = n.to_string();
        let ink = if t > 0.5 { WHITE } else { BLACK };
        c.text(
            x0 + col * cell + (cell - 4 - Canvas::text_width(&s, 3)) / 2,
            y0 + r * cell + (cell - 4 - 24) / 2,
            &s,
            3,
            ink,
        );
    }
    c
}
