//! Line plots as PNG, without a plotting dependency: panels of series against a shared
//! x axis, each panel scaled to its own data, grey zero line and frame.

use image::{Rgb, RgbImage};

pub const GROUND_TRUTH: Rgb<u8> = Rgb([30, 30, 30]);
pub const ESTIMATE: Rgb<u8> = Rgb([40, 90, 200]);

/// One series: points (x, y) in one colour; NaN y values leave a gap.
pub struct Series<'a> {
    pub points: &'a [(f64, f64)],
    pub colour: Rgb<u8>,
}

/// The panels stacked vertically, `panel_h` pixels each, `width` wide.
pub fn stacked_panels(width: u32, panel_h: u32, panels: &[Vec<Series>]) -> RgbImage {
    let mut img = RgbImage::from_pixel(width, panel_h * panels.len() as u32, Rgb([255; 3]));
    let (mut xmin, mut xmax) = (f64::INFINITY, f64::NEG_INFINITY);
    for s in panels.iter().flatten() {
        for &(x, _) in s.points {
            xmin = xmin.min(x);
            xmax = xmax.max(x);
        }
    }
    if !xmax.is_finite() || xmax <= xmin {
        xmax = xmin + 1.0;
    }
    for (i, series) in panels.iter().enumerate() {
        let y0 = i as u32 * panel_h;
        draw_panel(&mut img, y0, panel_h, (xmin, xmax), series);
    }
    img
}

fn draw_panel(img: &mut RgbImage, y0: u32, h: u32, (xmin, xmax): (f64, f64), series: &[Series]) {
    let w = img.width();
    let (mut ymin, mut ymax) = (f64::INFINITY, f64::NEG_INFINITY);
    for s in series {
        for &(_, y) in s.points.iter().filter(|p| p.1.is_finite()) {
            ymin = ymin.min(y);
            ymax = ymax.max(y);
        }
    }
    if !ymax.is_finite() || ymax <= ymin {
        let c = if ymax.is_finite() { ymin } else { 0.0 };
        (ymin, ymax) = (c - 0.5, c + 0.5);
    }
    let pad = 0.05 * (ymax - ymin);
    let (ymin, ymax) = (ymin - pad, ymax + pad);
    let margin = 6.0;
    let px = |x: f64| margin + (x - xmin) / (xmax - xmin) * (w as f64 - 2.0 * margin);
    let py = |y: f64| y0 as f64 + margin + (ymax - y) / (ymax - ymin) * (h as f64 - 2.0 * margin);
    let grey = Rgb([190, 190, 190]);
    for x in 0..w {
        put(img, x as f64, (y0 + h - 1) as f64, grey);
        put(img, x as f64, y0 as f64, grey);
    }
    if ymin < 0.0 && ymax > 0.0 {
        for x in 0..w {
            put(img, x as f64, py(0.0), Rgb([225, 225, 225]));
        }
    }
    for s in series {
        for pair in s.points.windows(2) {
            let (a, b) = (pair[0], pair[1]);
            if a.1.is_finite() && b.1.is_finite() {
                line(img, (px(a.0), py(a.1)), (px(b.0), py(b.1)), s.colour);
            }
        }
    }
}

fn put(img: &mut RgbImage, x: f64, y: f64, c: Rgb<u8>) {
    if x >= 0.0 && y >= 0.0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, c);
    }
}

fn line(img: &mut RgbImage, a: (f64, f64), b: (f64, f64), c: Rgb<u8>) {
    let steps = (b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil().max(1.0) as u32;
    for k in 0..=steps {
        let t = k as f64 / steps as f64;
        put(img, a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1), c);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_rising_line_goes_from_bottom_left_to_top_right() {
        let pts = [(0.0, 0.0), (1.0, 1.0)];
        let img = stacked_panels(
            100,
            50,
            &[vec![Series {
                points: &pts,
                colour: ESTIMATE,
            }]],
        );
        let blue = |x: u32, y: u32| *img.get_pixel(x, y) == ESTIMATE;
        assert!((40..50).any(|y| blue(7, y)), "no line near the bottom left");
        assert!((0..10).any(|y| blue(93, y)), "no line near the top right");
        assert!(!(0..10).any(|y| blue(7, y)), "the line starts at the top");
    }
}
