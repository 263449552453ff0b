//! XFeat through ONNX Runtime: the backbone in `models/xfeat_backbone.onnx`, and
//! the sparse post-processing its README gives (softmax over 65 cells, pixel shuffle, 5x5
//! NMS above 0.05, score times reliability, top-k, bicubic descriptor sampling).

use std::path::Path;

use super::onnx::OnnxModel;
use super::{FeatureError, FeatureExtractor, Features, Keypoint};
use crate::data::image::GrayImage;

pub struct Xfeat {
    model: OnnxModel,
    max_keypoints: usize,
}

impl Xfeat {
    pub fn new(model: &Path, max_keypoints: usize) -> Result<Xfeat, FeatureError> {
        let model = OnnxModel::load(model)
            .map_err(|e| FeatureError::Backend("XFeat".into(), e.to_string()))?;
        Ok(Xfeat {
            model,
            max_keypoints,
        })
    }
}

/// Bilinear resize of a grayscale image to `w x h`, as floats in [0, 1].
fn resize(image: &GrayImage, w: usize, h: usize) -> Vec<f32> {
    let (sw, sh) = (image.width as usize, image.height as usize);
    let (fx, fy) = (sw as f32 / w as f32, sh as f32 / h as f32);
    let at = |x: usize, y: usize| image.data[y * sw + x] as f32 / 255.0;
    let mut out = vec![0.0; w * h];
    for y in 0..h {
        let sy = ((y as f32 + 0.5) * fy - 0.5).clamp(0.0, (sh - 1) as f32);
        let (y0, ty) = (sy.floor() as usize, sy - sy.floor());
        let y1 = (y0 + 1).min(sh - 1);
        for x in 0..w {
            let sx = ((x as f32 + 0.5) * fx - 0.5).clamp(0.0, (sw - 1) as f32);
            let (x0, tx) = (sx.floor() as usize, sx - sx.floor());
            let x1 = (x0 + 1).min(sw - 1);
            let top = at(x0, y0) * (1.0 - tx) + at(x1, y0) * tx;
            let bottom = at(x0, y1) * (1.0 - tx) + at(x1, y1) * tx;
            out[y * w + x] = top * (1.0 - ty) + bottom * ty;
        }
    }
    out
}

/// PyTorch's cubic convolution weights (a = -0.75) for a fractional offset `t`.
fn cubic_weights(t: f32) -> [f32; 4] {
    let a = -0.75f32;
    let near = |x: f32| ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0;
    let far = |x: f32| ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a;
    [far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)]
}

/// Bicubic sample of a [c, h, w] map at map coordinates (ix, iy), zero outside.
fn bicubic(map: &[f32], c: usize, h: usize, w: usize, ix: f32, iy: f32, out: &mut [f32]) {
    let (x0, y0) = (ix.floor(), iy.floor());
    let (wx, wy) = (cubic_weights(ix - x0), cubic_weights(iy - y0));
    out.iter_mut().for_each(|v| *v = 0.0);
    for (j, wyj) in wy.iter().enumerate() {
        let y = y0 as i64 - 1 + j as i64;
        if y < 0 || y >= h as i64 {
            continue;
        }
        for (i, wxi) in wx.iter().enumerate() {
            let x = x0 as i64 - 1 + i as i64;
            if x < 0 || x >= w as i64 {
                continue;
            }
            let k = y as usize * w + x as usize;
            for (ch, o) in out.iter_mut().enumerate().take(c) {
                *o += wyj * wxi * map[ch * h * w + k];
            }
        }
    }
}

impl FeatureExtractor for Xfeat {
    fn name(&self) -> &'static str {
        "xfeat"
    }

    /// The reference matcher's cosine threshold.
    fn min_similarity(&self) -> f32 {
        0.82
    }

    fn extract(&mut self, image: &GrayImage) -> Result<Features, FeatureError> {
        let err = |m: String| FeatureError::Backend("XFeat".into(), m);
        let (big_w, big_h) = (
            (image.width as usize / 32).max(1) * 32,
            (image.height as usize / 32).max(1) * 32,
        );
        let input = resize(image, big_w, big_h);
        let outputs = self
            .model
            .run_f32(input, &[1, 1, big_h, big_w])
            .map_err(|e| err(e.to_string()))?;
        let get = |name: &str| {
            outputs
                .iter()
                .find(|(n, _, _)| n == name)
                .map(|(_, s, d)| (s.clone(), d))
                .ok_or_else(|| err(format!("the model has no output {name:?}")))
        };
        let (fs, feats) = get("feats")?;
        let (_, logits) = get("keypoint_logits")?;
        let (_, reliability) = get("heatmap")?;
        let (c, h, w) = (fs[1] as usize, fs[2] as usize, fs[3] as usize);
        if h * 8 != big_h || w * 8 != big_w || c == 0 {
            return Err(err(format!(
                "feats of shape {fs:?} for a {big_w}x{big_h} input"
            )));
        }
        // 1. Unit descriptors over the channel axis.
        let mut dense = feats.clone();
        for k in 0..h * w {
            let n = (0..c)
                .map(|ch| dense[ch * h * w + k].powi(2))
                .sum::<f32>()
                .sqrt();
            let n = n.max(1e-12);
            for ch in 0..c {
                dense[ch * h * w + k] /= n;
            }
        }
        // 2. Softmax over 65 cells, the dustbin dropped, shuffled back to full size.
        let mut heat = vec![0.0f32; big_w * big_h];
        for bi in 0..h {
            for bj in 0..w {
                let k = bi * w + bj;
                let m = (0..65)
                    .map(|ch| logits[ch * h * w + k])
                    .fold(f32::MIN, f32::max);
                let z: f32 = (0..65).map(|ch| (logits[ch * h * w + k] - m).exp()).sum();
                for ch in 0..64 {
                    let p = (logits[ch * h * w + k] - m).exp() / z;
                    heat[(8 * bi + ch / 8) * big_w + 8 * bj + ch % 8] = p;
                }
            }
        }
        // 3. 5x5 non-maximum suppression above 0.05; 4. score times reliability.
        let mut candidates = Vec::new();
        for y in 0..big_h {
            for x in 0..big_w {
                let v = heat[y * big_w + x];
                if v <= 0.05 {
                    continue;
                }
                let mut is_max = true;
                'window: for yy in y.saturating_sub(2)..(y + 3).min(big_h) {
                    for xx in x.saturating_sub(2)..(x + 3).min(big_w) {
                        if heat[yy * big_w + xx] > v {
                            is_max = false;
                            break 'window;
                        }
                    }
                }
                if !is_max {
                    continue;
                }
                // Reliability at the pixel, bilinear on the 1/8 map (centre-aligned).
                let (rx, ry) = (
                    ((x as f32 + 0.5) / 8.0 - 0.5).clamp(0.0, (w - 1) as f32),
                    ((y as f32 + 0.5) / 8.0 - 0.5).clamp(0.0, (h - 1) as f32),
                );
                let (x0, y0) = (rx.floor() as usize, ry.floor() as usize);
                let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
                let (tx, ty) = (rx - x0 as f32, ry - y0 as f32);
                let r = |xx: usize, yy: usize| reliability[yy * w + xx];
                let rel = (r(x0, y0) * (1.0 - tx) + r(x1, y0) * tx) * (1.0 - ty)
                    + (r(x0, y1) * (1.0 - tx) + r(x1, y1) * tx) * ty;
                candidates.push((v * rel, x, y));
            }
        }
        candidates.sort_by(|a, b| b.0.total_cmp(&a.0).then((a.2, a.1).cmp(&(b.2, b.1))));
        candidates.truncate(self.max_keypoints);
        // 5. Bicubic descriptors at the keypoints (grid 2x/(W-1) - 1, align_corners false).
        let (sx, sy) = (
            image.width as f32 / big_w as f32,
            image.height as f32 / big_h as f32,
        );
        let mut out = Features {
            keypoints: Vec::with_capacity(candidates.len()),
            dim: c,
            descriptors: Vec::with_capacity(candidates.len() * c),
        };
        let mut d = vec![0.0f32; c];
        for &(score, x, y) in &candidates {
            let gx = 2.0 * x as f32 / (big_w - 1) as f32 - 1.0;
            let gy = 2.0 * y as f32 / (big_h - 1) as f32 - 1.0;
            let ix = ((gx + 1.0) * w as f32 - 1.0) / 2.0;
            let iy = ((gy + 1.0) * h as f32 - 1.0) / 2.0;
            bicubic(&dense, c, h, w, ix, iy, &mut d);
            let n = d.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
            out.descriptors.extend(d.iter().map(|v| v / n));
            out.keypoints.push(Keypoint {
                x: (x as f32 + 0.5) * sx,
                y: (y as f32 + 0.5) * sy,
                score,
            });
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cubic_weights_sum_to_one_and_interpolate() {
        for t in [0.0f32, 0.25, 0.5, 0.9] {
            let w = cubic_weights(t);
            assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        }
        assert_eq!(cubic_weights(0.0), [0.0, 1.0, 0.0, 0.0]);
    }
}
