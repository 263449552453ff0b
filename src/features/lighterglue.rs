//! LighterGlue (the 3-layer LightGlue trained for XFeat) as ONNX: matches between two sets of
//! XFeat keypoints and unit descriptors, each with its image's size. The real-data issue's
//! matcher comparison sets it beside the mutual nearest neighbours of `matching`.

use std::path::Path;

use super::matching::Match;
use super::onnx::{OnnxError, OnnxModel, OutputValues};
use super::Features;

/// LighterGlue's file name inside the models folder.
pub const LIGHTERGLUE_MODEL: &str = "lighterglue_L3.onnx";

/// A match counts above this score (the model's own post-processing, models/README.md).
pub const MIN_SCORE: f32 = 0.1;

/// XFeat's descriptor length, the only one the model takes.
const DIM: usize = 64;

pub struct LighterGlue {
    model: OnnxModel,
}

impl LighterGlue {
    pub fn load(path: &Path) -> Result<LighterGlue, OnnxError> {
        Ok(LighterGlue {
            model: OnnxModel::load(path)?,
        })
    }

    /// The matches between `a` (in an image of `size_a`, width and height) and `b`, their
    /// score as the similarity; none when either set is empty.
    pub fn match_pairs(
        &mut self,
        a: &Features,
        size_a: (u32, u32),
        b: &Features,
        size_b: (u32, u32),
    ) -> Result<Vec<Match>, OnnxError> {
        if a.is_empty() || b.is_empty() {
            return Ok(Vec::new());
        }
        if a.dim != DIM || b.dim != DIM {
            return Err(OnnxError::Run {
                path: LIGHTERGLUE_MODEL.into(),
                message: format!(
                    "descriptors of {} and {} floats; LighterGlue takes XFeat's {DIM}",
                    a.dim, b.dim
                ),
            });
        }
        let inputs = vec![
            ("kpts0", normalised(a, size_a), vec![1, a.len(), 2]),
            ("kpts1", normalised(b, size_b), vec![1, b.len(), 2]),
            ("desc0", a.descriptors.clone(), vec![1, a.len(), DIM]),
            ("desc1", b.descriptors.clone(), vec![1, b.len(), DIM]),
        ];
        let outputs = self.model.run_named_f32(inputs)?;
        let find = |name: &str| outputs.iter().find(|(n, ..)| n == name).map(|(_, _, v)| v);
        let (Some(OutputValues::I64(pairs)), Some(OutputValues::F32(scores))) =
            (find("matches"), find("scores"))
        else {
            return Err(OnnxError::Run {
                path: LIGHTERGLUE_MODEL.into(),
                message: "no int64 `matches` and float `scores` among the outputs".into(),
            });
        };
        Ok(pairs
            .chunks_exact(2)
            .zip(scores)
            .filter(|(p, &s)| {
                s > MIN_SCORE
                    && (0..a.len() as i64).contains(&p[0])
                    && (0..b.len() as i64).contains(&p[1])
            })
            .map(|(p, &s)| Match {
                a: p[0] as u32,
                b: p[1] as u32,
                similarity: s,
            })
            .collect())
    }
}

/// Keypoints as the model takes them: (k - size / 2) / (max(W, H) / 2), k in the
/// reference's pixel convention (centres at integers; ours are at +0.5).
fn normalised(f: &Features, (w, h): (u32, u32)) -> Vec<f32> {
    let (cx, cy) = (w as f32 / 2.0, h as f32 / 2.0);
    let scale = w.max(h) as f32 / 2.0;
    f.keypoints
        .iter()
        .flat_map(|k| [(k.x - 0.5 - cx) / scale, (k.y - 0.5 - cy) / scale])
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::Keypoint;

    #[test]
    fn keypoints_are_centred_and_scaled_by_the_longer_side() {
        let f = Features {
            keypoints: vec![
                Keypoint {
                    x: 320.5,
                    y: 240.5,
                    score: 1.0,
                },
                Keypoint {
                    x: 640.5,
                    y: 0.5,
                    score: 1.0,
                },
            ],
            dim: DIM,
            descriptors: vec![0.0; 2 * DIM],
        };
        assert_eq!(normalised(&f, (640, 480)), vec![0.0, 0.0, 1.0, -0.75]);
    }
}
