//! Fuzzing on stable Rust: a seeded mutation loop over every input format the daemon and the
//! tools read. Each target starts from a valid input, mutates it (bit flips, bytes set,
//! inserted, deleted, duplicated, truncated, numbers swapped for extreme ones) and feeds it to
//! the reader. The property: no panic, no single allocation over `ALLOCATION_BOUND`, and an
//! error that names the input (its file; a frame's field for the frame protocol).
//!
//! A short round runs in the test suite; `tools/fuzz.sh SECONDS` runs longer rounds
//! (`GSRELOC_FUZZ_SECONDS` per target) and prints the inputs tried per target.

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use gsreloc::daemon::config::TrackConfig;
use gsreloc::daemon::protocol::{encode_frame, FrameReader, PixelFormat};
use gsreloc::data::kitti360::Kitti360;
use gsreloc::map::road::RoadGrid;
use gsreloc::map::tileset::{write_road, write_tileset, Source};
use gsreloc::map::TileSet;
use gsreloc::scratch::ScratchDir;
use gsreloc::splat::ply::{read_ply, write_ply};
use gsreloc::splat::random_scene;
use rand::{Rng, SeedableRng};

/// The largest single allocation a reader may make for these inputs (each under 1 MiB): a
/// reader that believes a size field it read allocates far more.
const ALLOCATION_BOUND: usize = 64 << 20;

/// Counts the largest single allocation since the last reset.
struct Watch;

static LARGEST: AtomicUsize = AtomicUsize::new(0);

// SAFETY: every call is forwarded unchanged to the system allocator; the watch only records
// the requested size.
unsafe impl GlobalAlloc for Watch {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::Relaxed);
        // SAFETY: the caller's layout, passed on.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System.alloc` with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        LARGEST.fetch_max(new_size, Ordering::Relaxed);
        // SAFETY: `ptr` came from `System.alloc` with this layout.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Watch = Watch;

type Rng64 = rand_pcg::Pcg64;

/// Values that break readers that trust them.
const EXTREMES: &[&str] = &[
    "0",
    "-1",
    "4294967295",
    "4294967296",
    "18446744073709551615",
    "nan",
    "inf",
    "-inf",
    "1e308",
    "1e-320",
    "",
    "\"\"",
];

/// One random change to `input`.
fn mutate(rng: &mut Rng64, input: &mut Vec<u8>) {
    let len = input.len();
    let at = |rng: &mut Rng64| rng.random_range(0..=len.max(1) - 1).min(len);
    match rng.random_range(0..8) {
        0 if len > 0 => {
            let i = at(rng).min(len - 1);
            input[i] ^= 1 << rng.random_range(0..8);
        }
        1 if len > 0 => {
            let i = at(rng).min(len - 1);
            input[i] = rng.random();
        }
        2 => {
            let i = at(rng);
            let n = rng.random_range(1..16);
            let bytes: Vec<u8> = (0..n).map(|_| rng.random()).collect();
            input.splice(i..i, bytes);
        }
        3 if len > 0 => {
            let i = at(rng).min(len - 1);
            let n = rng.random_range(1..=(len - i).min(64));
            input.drain(i..i + n);
        }
        4 => input.truncate(at(rng)),
        5 if len > 0 => {
            let i = at(rng).min(len - 1);
            let n = rng.random_range(1..=(len - i).min(256));
            let copy = input[i..i + n].to_vec();
            let j = at(rng);
            input.splice(j..j, copy);
        }
        6 => {
            // A number in the text swapped for an extreme one.
            let digits: Vec<usize> = (0..len).filter(|&i| input[i].is_ascii_digit()).collect();
            if let Some(&i) = digits.get(rng.random_range(0..digits.len().max(1))) {
                let mut j = i;
                while j < len && (input[j].is_ascii_digit() || b".e-+".contains(&input[j])) {
                    j += 1;
                }
                let with = EXTREMES[rng.random_range(0..EXTREMES.len())]
                    .as_bytes()
                    .to_vec();
                input.splice(i..j, with);
            }
        }
        _ => {
            // A little-endian u32 set to an extreme (binary headers and counts).
            if len >= 4 {
                let i = rng.random_range(0..=len - 4);
                let v: u32 = [0, 1, u32::MAX, u32::MAX / 2, 1 << 31][rng.random_range(0..5)];
                input[i..i + 4].copy_from_slice(&v.to_le_bytes());
            }
        }
    }
}

/// What a round found.
struct Round {
    name: &'static str,
    tried: u64,
    failures: Vec<String>,
}

/// How long each target runs: `GSRELOC_FUZZ_SECONDS`, else a short round for the suite.
fn budget() -> (Duration, u64) {
    match std::env::var("GSRELOC_FUZZ_SECONDS")
        .ok()
        .and_then(|s| s.parse::<f64>().ok())
    {
        Some(s) => (Duration::from_secs_f64(s), u64::MAX),
        None => (Duration::from_secs(20), 300),
    }
}

/// Runs `check` on mutations of `seed` (1-4 changes each) until the budget is spent. `check`
/// returns `Err` with a reason when the property fails; a panic is a failure too.
fn round(
    name: &'static str,
    seed: &[u8],
    mut check: impl FnMut(&[u8]) -> Result<(), String>,
) -> Round {
    let (time, cases) = budget();
    let mut rng = Rng64::seed_from_u64(name.len() as u64 * 7919);
    let start = Instant::now();
    let mut r = Round {
        name,
        tried: 0,
        failures: Vec::new(),
    };
    while r.tried < cases && start.elapsed() < time {
        let mut input = seed.to_vec();
        for _ in 0..rng.random_range(1..=4) {
            mutate(&mut rng, &mut input);
        }
        LARGEST.store(0, Ordering::Relaxed);
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| check(&input)));
        let largest = LARGEST.load(Ordering::Relaxed);
        let failure = match outcome {
            Err(_) => Some("panicked".to_string()),
            Ok(Err(why)) => Some(why),
            Ok(Ok(())) if largest > ALLOCATION_BOUND => {
                Some(format!("allocated {largest} bytes at once"))
            }
            Ok(Ok(())) => None,
        };
        if let Some(why) = failure {
            let head: String = input.iter().take(48).map(|b| format!("{b:02x}")).collect();
            r.failures.push(format!("{why} (input starts {head})"));
        }
        r.tried += 1;
    }
    println!(
        "fuzz {name}: {} inputs tried, {} failures",
        r.tried,
        r.failures.len()
    );
    r
}

fn assert_clean(r: Round) {
    assert!(
        r.failures.is_empty(),
        "{}: {} of {} inputs failed, the first: {}",
        r.name,
        r.failures.len(),
        r.tried,
        r.failures[0]
    );
    assert!(r.tried > 0);
}

fn scratch(name: &str) -> ScratchDir {
    ScratchDir::new(&format!("fuzz-{name}")).unwrap()
}

/// The error, if any, must name `file`.
fn names<E: std::fmt::Display>(result: Result<impl Sized, E>, file: &str) -> Result<(), String> {
    match result {
        Ok(_) => Ok(()),
        Err(e) if e.to_string().contains(file) => Ok(()),
        Err(e) => Err(format!("the error does not name {file}: {e}")),
    }
}

fn seeds() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/fuzz-seeds")
}

#[test]
fn fuzz_the_frame_protocol() {
    let (w, h) = (8u32, 6u32);
    let px: Vec<u8> = (0..w * h * 3).map(|i| i as u8).collect();
    let mut seed = encode_frame(1.0, w, h, PixelFormat::Rgb8, &px);
    seed.extend(encode_frame(1.1, w, h, PixelFormat::Rgb8, &px));
    let r = round("frame protocol", &seed, |input| {
        let mut reader = FrameReader::new(input);
        reader.expect_size(w, h);
        let mut payload = Vec::new();
        // Every call consumes input or ends the stream: at most one call a byte, and more.
        for _ in 0..=input.len() + 2 {
            match reader.next(&mut payload) {
                Ok(None) => break,
                Ok(Some(hd)) if (hd.width, hd.height) != (w, h) => {
                    return Err(format!("a {}x{} frame passed", hd.width, hd.height));
                }
                Ok(Some(_)) => {}
                Err(e) if e.to_string().is_empty() => return Err("an empty error".into()),
                Err(e) if !e.recoverable() => break,
                Err(_) => {}
            }
            if payload.capacity() > (w * h * 3) as usize {
                return Err(format!("the payload grew to {}", payload.capacity()));
            }
        }
        Ok(())
    });
    assert_clean(r);
}

#[test]
fn fuzz_the_track_toml() {
    let dir = scratch("toml");
    let path = dir.join("input-track.toml");
    let seed =
        std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/track_lavapipe.toml"))
            .unwrap();
    let r = round("track TOML", &seed, |input| {
        std::fs::write(&path, input).unwrap();
        names(TrackConfig::read(&path), "input-track.toml")
    });
    std::fs::remove_dir_all(&dir).ok();
    assert_clean(r);
}

#[test]
fn fuzz_ply() {
    let dir = scratch("ply");
    let path = dir.join("input.ply");
    write_ply(&path, &random_scene(20, (2.0, 6.0), 0.4, 3)).unwrap();
    let seed = std::fs::read(&path).unwrap();
    let r = round("PLY", &seed, |input| {
        std::fs::write(&path, input).unwrap();
        names(read_ply(&path), "input.ply")
    });
    std::fs::remove_dir_all(&dir).ok();
    assert_clean(r);
}

#[test]
fn fuzz_tum() {
    let dir = scratch("tum");
    let path = dir.join("input.tum");
    let seed = b"# timestamp tx ty tz qx qy qz qw\n\
        1.0 0 0 0 0 0 0 1\n1.1 0.5 0.01 0 0 0 0.0499792 0.9987503\n\
        1.2 1.0 0.02 0 0 0 0.0998334 0.9950042\n"
        .to_vec();
    let r = round("TUM", &seed, |input| {
        std::fs::write(&path, input).unwrap();
        names(gsreloc::data::tum::read(&path), "input.tum")
    });
    std::fs::remove_dir_all(&dir).ok();
    assert_clean(r);
}

/// The KITTI-360 calibration and pose files, one of the five mutated per input.
#[test]
fn fuzz_kitti360_calibration_and_poses() {
    const FILES: [&str; 5] = [
        "calibration/perspective.txt",
        "calibration/calib_cam_to_pose.txt",
        "calibration/calib_cam_to_velo.txt",
        "data_poses/seq/poses.txt",
        "data_poses/seq/cam0_to_world.txt",
    ];
    let files = FILES;
    let src = seeds().join("kitti360");
    let originals: Vec<Vec<u8>> = files
        .iter()
        .map(|f| std::fs::read(src.join(f)).unwrap())
        .collect();
    let root = scratch("kitti360");
    for f in files {
        std::fs::create_dir_all(root.join(f).parent().unwrap()).unwrap();
    }
    let restore = |root: &Path| {
        for (f, bytes) in files.iter().zip(&originals) {
            std::fs::write(root.join(f), bytes).unwrap();
        }
    };
    restore(&root);
    Kitti360::open(&root, "seq", None).expect("the seed root opens");
    let root_name = root.display().to_string();
    for (k, &file) in FILES.iter().enumerate() {
        let name = Path::new(file).file_name().unwrap().to_str().unwrap();
        let r = round(name, &originals[k], |input| {
            restore(&root);
            std::fs::write(root.join(file), input).unwrap();
            // The error names the file it is about, which may be another of the root's.
            names(Kitti360::open(&root, "seq", None), &root_name)
        });
        assert_clean(r);
    }
    std::fs::remove_dir_all(&root).ok();
}

/// The tile set's manifest, region index, voxel table, Gaussians and road grid, one mutated
/// per input;
/// a set that opens must also verify or refuse each voxel by name.
#[test]
fn fuzz_the_tile_set() {
    let dir = scratch("tiles");
    let good = dir.join("good");
    let source = Source {
        dataset: "synthetic".into(),
        sequence: "seq".into(),
        frames: "0-9".into(),
        camera: None,
        background: None,
    };
    write_tileset(&good, &random_scene(300, (2.0, 30.0), 8.0, 4), 1.0, source).unwrap();
    let points: Vec<[f32; 3]> = (0..2000)
        .map(|i| {
            [
                (i % 50) as f32 * 0.4,
                (i / 50) as f32 * 0.3,
                0.01 * i as f32,
            ]
        })
        .collect();
    write_road(&good, &RoadGrid::from_points(&points, 2.0)).unwrap();
    const FILES: [&str; 5] = [
        "manifest.toml",
        "regions.bin",
        "voxels.bin",
        "gaussians.bin",
        "road.bin",
    ];
    let files = FILES;
    let originals: Vec<Vec<u8>> = files
        .iter()
        .map(|f| std::fs::read(good.join(f)).unwrap())
        .collect();
    let set = dir.join("set");
    std::fs::create_dir_all(&set).unwrap();
    let set_name = set.display().to_string();
    for (k, &file) in FILES.iter().enumerate() {
        let r = round(file, &originals[k], |input| {
            for (f, bytes) in files.iter().zip(&originals) {
                std::fs::write(set.join(f), bytes).unwrap();
            }
            std::fs::write(set.join(file), input).unwrap();
            // The error names the file it is about (a manifest can point elsewhere).
            let t = match TileSet::open(&set) {
                Ok(t) => t,
                Err(e) => return names(Err::<(), _>(e), &set_name),
            };
            // A query first, so that a region's records are first checked by it.
            names(t.within(10.0, 10.0, 20.0), &set_name)?;
            names(t.verify_all(), &set_name)?;
            for i in 0..t.voxels().len() {
                names(t.gaussians_of(i), &set_name)?;
            }
            Ok(())
        });
        assert_clean(r);
    }
    std::fs::remove_dir_all(&dir).ok();
}
