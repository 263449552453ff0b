//! SIFT and ORB from OpenCV (no model needed). Descriptors become rows the common matcher
//! compares by dot product: SIFT's 128 floats normalised to unit length; ORB's 256 bits as
//! ±1/16, whose dot product is 1 - 2·hamming/256.

use opencv::core::{KeyPoint, Mat, Ptr, Vector, CV_8U};
use opencv::features2d::{ORB_ScoreType, ORB, SIFT};
use opencv::prelude::*;

use super::{FeatureError, FeatureExtractor, Features, Keypoint};
use crate::data::image::GrayImage;

fn cv_err(what: &str) -> impl Fn(opencv::Error) -> FeatureError + '_ {
    move |e| FeatureError::Backend(what.to_string(), e.to_string())
}

fn detect(
    f: &mut impl Feature2DTrait,
    name: &str,
    image: &GrayImage,
) -> Result<(Vector<KeyPoint>, Mat), FeatureError> {
    let mat = Mat::new_rows_cols_with_data(image.height as i32, image.width as i32, &image.data)
        .map_err(cv_err(name))?;
    let mut kps = Vector::<KeyPoint>::new();
    let mut desc = Mat::default();
    f.detect_and_compute(&mat, &Mat::default(), &mut kps, &mut desc, false)
        .map_err(cv_err(name))?;
    Ok((kps, desc))
}

fn keypoints(kps: &Vector<KeyPoint>) -> Vec<Keypoint> {
    kps.iter()
        .map(|k| Keypoint {
            // OpenCV puts pixel centres at integers, we at +0.5.
            x: k.pt().x + 0.5,
            y: k.pt().y + 0.5,
            score: k.response(),
        })
        .collect()
}

pub struct Sift {
    inner: Ptr<SIFT>,
    max_keypoints: usize,
}

impl Sift {
    pub fn new(max_keypoints: usize) -> Result<Sift, FeatureError> {
        Ok(Sift {
            inner: SIFT::create(max_keypoints as i32, 3, 0.04, 10.0, 1.6)
                .map_err(cv_err("SIFT"))?,
            max_keypoints,
        })
    }
}

impl FeatureExtractor for Sift {
    fn name(&self) -> &'static str {
        "sift"
    }

    fn min_similarity(&self) -> f32 {
        0.85
    }

    fn extract(&mut self, image: &GrayImage) -> Result<Features, FeatureError> {
        let (kps, desc) = detect(&mut self.inner, "SIFT", image)?;
        let mut out = Features {
            keypoints: keypoints(&kps),
            dim: 128,
            descriptors: Vec::with_capacity(kps.len() * 128),
        };
        for r in 0..desc.rows() {
            let row: &[f32] = desc.at_row::<f32>(r).map_err(cv_err("SIFT"))?;
            let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
            out.descriptors.extend(row.iter().map(|v| v / norm));
        }
        out.keep_strongest(self.max_keypoints);
        Ok(out)
    }
}

pub struct Orb {
    inner: Ptr<ORB>,
    max_keypoints: usize,
}

impl Orb {
    pub fn new(max_keypoints: usize) -> Result<Orb, FeatureError> {
        Ok(Orb {
            inner: ORB::create(
                max_keypoints as i32,
                1.2,
                8,
                31,
                0,
                2,
                ORB_ScoreType::HARRIS_SCORE,
                31,
                20,
            )
            .map_err(cv_err("ORB"))?,
            max_keypoints,
        })
    }
}

impl FeatureExtractor for Orb {
    fn name(&self) -> &'static str {
        "orb"
    }

    /// At most 48 of the 256 bits differ.
    fn min_similarity(&self) -> f32 {
        1.0 - 2.0 * 48.0 / 256.0
    }

    fn extract(&mut self, image: &GrayImage) -> Result<Features, FeatureError> {
        let (kps, desc) = detect(&mut self.inner, "ORB", image)?;
        let mut out = Features {
            keypoints: keypoints(&kps),
            dim: 256,
            descriptors: Vec::with_capacity(kps.len() * 256),
        };
        if desc.rows() > 0 && desc.typ() != CV_8U {
            return Err(FeatureError::Backend(
                "ORB".into(),
                format!("descriptor type {} (expected 8-bit)", desc.typ()),
            ));
        }
        for r in 0..desc.rows() {
            let row: &[u8] = desc.at_row::<u8>(r).map_err(cv_err("ORB"))?;
            for byte in row {
                for bit in 0..8 {
                    out.descriptors.push(if byte >> bit & 1 == 1 {
                        1.0 / 16.0
                    } else {
                        -1.0 / 16.0
                    });
                }
            }
        }
        out.keep_strongest(self.max_keypoints);
        Ok(out)
    }
}
