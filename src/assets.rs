//! Where the files gsreloc ships with are found: the learned model (`models/`) and the small
//! real 7-Scenes subset (`tests/data/`). A clone must run without being told where it is,
//! and from any working directory, so nothing here is relative to the working directory.

use std::path::{Path, PathBuf};

/// The XFeat backbone's file name inside the models folder.
pub const XFEAT_MODEL: &str = "xfeat_backbone.onnx";

/// The repository this binary was built from (where `cargo build` ran).
fn build_repository() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The first of `dir`'s ancestors (itself included) holding `rel`.
fn ancestor_with(dir: &Path, rel: &str) -> Option<PathBuf> {
    dir.ancestors().map(|d| d.join(rel)).find(|p| p.exists())
}

/// The folder of learned models: `GSRELOC_MODELS` when set; else a `models/` beside the
/// executable or in one of its parents (`target/release/gsreloc` finds the repository's,
/// and so does an installed copy that has its models beside it); else the repository the
/// binary was built from.
pub fn models_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("GSRELOC_MODELS") {
        return PathBuf::from(dir);
    }
    let probe = format!("models/{XFEAT_MODEL}");
    std::env::current_exe()
        .ok()
        .and_then(|exe| exe.parent().and_then(|d| ancestor_with(d, &probe)))
        .and_then(|p| p.parent().map(Path::to_path_buf))
        .unwrap_or_else(|| build_repository().join("models"))
}

/// The XFeat backbone gsreloc uses unless told otherwise.
pub fn xfeat_model() -> PathBuf {
    models_dir().join(XFEAT_MODEL)
}

/// LighterGlue, for the matcher comparison (`eval single --matcher lighterglue`).
pub fn lighterglue_model() -> PathBuf {
    models_dir().join("lighterglue_L3.onnx")
}

/// The real 7-Scenes subset committed with the repository (frames 0-80 of chess), which the
/// tests and the demo use; the whole sequence stays outside, behind `GSRELOC_DATA`.
pub fn chess_subset() -> PathBuf {
    build_repository().join("tests/data/7scenes-chess")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_committed_model_and_data_are_found_from_any_working_directory() {
        // The test binary lives under target/, inside the repository, so the ancestor
        // search must find the repository's own models folder.
        let model = xfeat_model();
        assert!(model.is_file(), "{}", model.display());
        assert!(model.is_absolute(), "{}", model.display());
        assert!(chess_subset().join("camera-intrinsics.txt").is_file());
    }
}
