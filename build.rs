//! Compiles every `shaders-glsl/*.comp` kernel to SPIR-V and embeds the words in the crate
//! (`$OUT_DIR/shaders.rs`, included by `src/gpu/shaders.rs`). A compile error stops the build
//! with glslang's `file:line: error:` message.

use std::path::Path;

fn main() {
    let dir = Path::new("shaders-glsl");
    println!("cargo:rerun-if-changed=shaders-glsl");
    let optimize = std::env::var("PROFILE").is_ok_and(|p| p == "release");
    let shaders = match gsreloc_shaderbuild::compile_dir(dir, optimize) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("shader compilation failed:\n{e}");
            std::process::exit(1);
        }
    };
    for s in &shaders {
        for src in &s.sources {
            println!("cargo:rerun-if-changed={}", src.display());
        }
    }
    let out = Path::new(&std::env::var("OUT_DIR").expect("cargo sets OUT_DIR")).join("shaders.rs");
    std::fs::write(&out, gsreloc_shaderbuild::embed_source(&shaders))
        .unwrap_or_else(|e| panic!("cannot write {}: {e}", out.display()));
}
