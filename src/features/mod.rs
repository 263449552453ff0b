//! Image features behind one trait: OpenCV SIFT and ORB, and XFeat through ONNX Runtime;
//! descriptor matching by mutual nearest neighbours (CPU reference and GPU kernel).
//!
//! Keypoints are in our pixel convention (centres at +0.5); every descriptor set is a matrix
//! of f32 rows compared by dot product: unit vectors for SIFT and XFeat (cosine similarity),
//! ±1/√256 for ORB's 256 bits, so that one matcher serves all three.

#[cfg(feature = "onnx")]
pub mod lighterglue;
pub mod matching;
#[cfg(feature = "onnx")]
pub mod onnx;
#[cfg(feature = "opencv")]
pub mod opencv_features;
#[cfg(feature = "onnx")]
pub mod xfeat;

use crate::data::image::GrayImage;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Keypoint {
    pub x: f32,
    pub y: f32,
    pub score: f32,
}

/// Keypoints and their descriptors, `dim` floats a row.
#[derive(Debug, Clone, Default)]
pub struct Features {
    pub keypoints: Vec<Keypoint>,
    pub dim: usize,
    pub descriptors: Vec<f32>,
}

impl Features {
    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }

    /// Keeps the `n` highest-scoring keypoints (OpenCV may return a few more than asked:
    /// SIFT gives a point one keypoint per dominant orientation).
    pub fn keep_strongest(&mut self, n: usize) {
        if self.len() <= n {
            return;
        }
        let mut order: Vec<usize> = (0..self.len()).collect();
        order.sort_by(|&a, &b| {
            self.keypoints[b]
                .score
                .total_cmp(&self.keypoints[a].score)
                .then(a.cmp(&b))
        });
        order.truncate(n);
        order.sort_unstable();
        let keypoints = order.iter().map(|&i| self.keypoints[i]).collect();
        let descriptors = order
            .iter()
            .flat_map(|&i| self.descriptor(i).to_vec())
            .collect();
        self.keypoints = keypoints;
        self.descriptors = descriptors;
    }

    pub fn descriptor(&self, i: usize) -> &[f32] {
        &self.descriptors[i * self.dim..(i + 1) * self.dim]
    }
}

#[derive(Debug, thiserror::Error)]
pub enum FeatureError {
    #[error("{0}: {1}")]
    Backend(String, String),
    #[error("unknown feature kind {0:?} (expected sift, orb or xfeat)")]
    UnknownKind(String),
    #[error("{kind} needs {what}")]
    Unavailable { kind: String, what: String },
}

/// What turns a grayscale image into features.
pub trait FeatureExtractor {
    fn name(&self) -> &'static str;
    /// The similarity a match must reach (dot product of descriptor rows).
    fn min_similarity(&self) -> f32;
    fn extract(&mut self, image: &GrayImage) -> Result<Features, FeatureError>;
}

/// Which features to use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FeatureKind {
    Sift,
    Orb,
    Xfeat,
}

impl std::str::FromStr for FeatureKind {
    type Err = FeatureError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "sift" => Ok(FeatureKind::Sift),
            "orb" => Ok(FeatureKind::Orb),
            "xfeat" => Ok(FeatureKind::Xfeat),
            _ => Err(FeatureError::UnknownKind(s.into())),
        }
    }
}

/// The extractor of `kind`, with at most `max_keypoints`; XFeat loads `model`
/// (`xfeat_backbone.onnx`), and asking for it without one is an error.
pub fn extractor(
    kind: FeatureKind,
    max_keypoints: usize,
    model: Option<&std::path::Path>,
) -> Result<Box<dyn FeatureExtractor>, FeatureError> {
    match kind {
        #[cfg(feature = "opencv")]
        FeatureKind::Sift => Ok(Box::new(opencv_features::Sift::new(max_keypoints)?)),
        #[cfg(feature = "opencv")]
        FeatureKind::Orb => Ok(Box::new(opencv_features::Orb::new(max_keypoints)?)),
        #[cfg(feature = "onnx")]
        FeatureKind::Xfeat => {
            let path = model.ok_or_else(|| FeatureError::Unavailable {
                kind: "xfeat".into(),
                what: "a model: set the XFeat model path (models/xfeat_backbone.onnx)".into(),
            })?;
            Ok(Box::new(xfeat::Xfeat::new(path, max_keypoints)?))
        }
        #[allow(unreachable_patterns)]
        other => {
            let _ = (max_keypoints, model);
            Err(FeatureError::Unavailable {
                kind: format!("{other:?}"),
                what: "a build with the opencv (SIFT, ORB) or onnx (XFeat) feature".into(),
            })
        }
    }
}
