//! Image features. For now: loading ONNX Runtime and the learned models it runs
//! (OpenCV features, XFeat post-processing and matching arrive with relocalization).

#[cfg(feature = "onnx")]
pub mod onnx;
