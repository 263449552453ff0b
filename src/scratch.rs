//! A folder of the system's temporary directory for one piece of work (a test, a bench's
//! synthetic map), removed with everything in it when it is dropped. A test that fails
//! keeps its folder to be looked at, and says where.

use std::ops::Deref;
use std::path::{Path, PathBuf};

pub struct ScratchDir {
    path: PathBuf,
}

impl ScratchDir {
    /// An empty `gsreloc-{name}-{pid}` under the temporary directory. The process id makes
    /// it this process's own: one of that name is what an earlier process with the same id
    /// left, and is removed first.
    pub fn new(name: &str) -> std::io::Result<ScratchDir> {
        let path = std::env::temp_dir().join(format!("gsreloc-{name}-{}", std::process::id()));
        match std::fs::remove_dir_all(&path) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(e),
            _ => {}
        }
        std::fs::create_dir_all(&path)?;
        Ok(ScratchDir { path })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Deref for ScratchDir {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.path
    }
}

impl AsRef<Path> for ScratchDir {
    fn as_ref(&self) -> &Path {
        &self.path
    }
}

impl Drop for ScratchDir {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("kept {} (the work in it failed)", self.path.display());
            return;
        }
        // Nothing to do about a folder that cannot be removed but leave it.
        let _ = std::fs::remove_dir_all(&self.path);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_scratch_folder_starts_empty_and_goes_with_its_files() {
        let kept = {
            let d = ScratchDir::new("scratch-test").unwrap();
            std::fs::write(d.join("a"), b"x").unwrap();
            std::fs::create_dir(d.join("b")).unwrap();
            assert!(d.join("a").is_file());
            d.path().to_path_buf()
        };
        assert!(!kept.exists(), "{} left behind", kept.display());
        // A folder of the same name left over is emptied.
        std::fs::create_dir_all(&kept).unwrap();
        std::fs::write(kept.join("old"), b"x").unwrap();
        let d = ScratchDir::new("scratch-test").unwrap();
        assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 0);
    }
}
