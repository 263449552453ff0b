//! ONNX Runtime loads from the wheel (ORT_DYLIB_PATH) and runs the XFeat backbone.
#![cfg(feature = "onnx")]

use std::path::PathBuf;

use gsreloc::onnx::{runtime_version, OnnxModel};

fn models_dir() -> PathBuf {
    gsreloc::assets::models_dir()
}

#[test]
fn runtime_loads_and_reports_its_version() {
    let version = runtime_version().expect("ONNX Runtime (the README's test command installs it)");
    assert!(version.starts_with("1."), "version {version}");
}

#[test]
fn xfeat_backbone_has_the_documented_signature_and_shapes() {
    let path = models_dir().join("xfeat_backbone.onnx");
    let mut model = OnnxModel::load(&path).unwrap();
    let sig = model.signature();
    assert_eq!(sig.inputs, ["image"]);
    let mut outputs = sig.outputs.clone();
    outputs.sort();
    assert_eq!(outputs, ["feats", "heatmap", "keypoint_logits"]);
    let (h, w) = (64usize, 96usize);
    let image: Vec<f32> = (0..h * w)
        .map(|i| ((i * 7919) % 255) as f32 / 255.0)
        .collect();
    let shapes = model.run_f32_shapes(image, &[1, 1, h, w]).unwrap();
    for (name, shape) in sig.outputs.iter().zip(&shapes) {
        let channels = match name.as_str() {
            "feats" => 64,
            "keypoint_logits" => 65,
            _ => 1,
        };
        assert_eq!(
            shape,
            &vec![1, channels, (h / 8) as i64, (w / 8) as i64],
            "{name}"
        );
    }
}

#[test]
fn a_missing_model_is_a_clear_error() {
    let err = OnnxModel::load(&models_dir().join("no_such_model.onnx"))
        .err()
        .expect("missing file");
    assert!(err.to_string().contains("no_such_model.onnx"), "{err}");
}
