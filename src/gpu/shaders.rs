//! The SPIR-V of every kernel in `shaders-glsl/`, compiled by build.rs and embedded here.

#[allow(clippy::unreadable_literal)]
mod generated {
    include!(concat!(env!("OUT_DIR"), "/shaders.rs"));
}

pub use generated::ALL;

/// The embedded SPIR-V of a kernel by its file stem (`ncc` for `ncc.comp`).
pub fn spirv(name: &str) -> Option<&'static [u32]> {
    ALL.iter()
        .find(|(n, _)| *n == name)
        .map(|(_, words)| *words)
}
