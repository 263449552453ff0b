//! The tile-set format: round trip through the memory-mapped reader, radius queries, and
//! refusal of corrupted files by name.

use gsreloc::splat::gaussian::GAUSSIAN_BYTES;
use std::path::PathBuf;

use gsreloc::map::road::RoadGrid;
use gsreloc::map::tileset::{write_road, write_tileset, Source};
use gsreloc::map::{TileSet, VoxelKey};
use gsreloc::scratch::ScratchDir;
use gsreloc::splat::Gaussian;
use rand::{Rng, SeedableRng};

fn street(n: usize, seed: u64) -> Vec<Gaussian> {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    (0..n)
        .map(|_| Gaussian {
            mean: [
                rng.random_range(0.0..120.0),
                rng.random_range(-12.0..12.0),
                rng.random_range(0.0..10.0),
            ],
            log_scale: [-2.5; 3],
            rotation: [1.0, 0.0, 0.0, 0.0],
            colour: [rng.random(), rng.random(), rng.random()],
            opacity_logit: 1.0,
        })
        .collect()
}

/// A scratch folder (removed when the test ends) and the tile set's path in it.
fn folder(name: &str) -> (ScratchDir, PathBuf) {
    let d = ScratchDir::new(&format!("tiles-{name}")).unwrap();
    let town = d.join("town");
    (d, town)
}

fn source() -> Source {
    Source {
        dataset: "synthetic".into(),
        sequence: "synth_town_0000_sync".into(),
        frames: "0-349".into(),
        camera: None,
        background: None,
    }
}

#[test]
fn a_tile_set_round_trips_through_the_mapped_reader() {
    let (_scratch, dir) = folder("rt");
    let gaussians = street(20_000, 1);
    let m = write_tileset(&dir, &gaussians, 1.0, source()).unwrap();
    assert_eq!(m.gaussians, 20_000);
    let set = TileSet::open(&dir).unwrap();
    assert_eq!(set.voxels().len() as u64, m.voxels);
    let mut seen = 0;
    for (i, v) in set.voxels().iter().enumerate() {
        let key = VoxelKey::from_hash(v.key);
        for g in set.gaussians_of(i).unwrap() {
            assert_eq!(
                VoxelKey::of(g.mean[0] as f64, g.mean[1] as f64, 1.0),
                key,
                "a Gaussian sits in its mean's voxel"
            );
            seen += 1;
        }
    }
    assert_eq!(seen, 20_000);
    // The multiset of Gaussians is unchanged.
    let mut a: Vec<[u32; 3]> = gaussians.iter().map(|g| g.mean.map(f32::to_bits)).collect();
    let mut b: Vec<[u32; 3]> = (0..set.voxels().len())
        .flat_map(|i| {
            set.gaussians_of(i)
                .unwrap()
                .iter()
                .map(|g| g.mean.map(f32::to_bits))
                .collect::<Vec<_>>()
        })
        .collect();
    a.sort();
    b.sort();
    assert_eq!(a, b);
    // read_all, the start of a further training pass, returns the same Gaussians.
    let mut all: Vec<[u32; 3]> = set
        .read_all()
        .unwrap()
        .iter()
        .map(|g| g.mean.map(f32::to_bits))
        .collect();
    all.sort();
    assert_eq!(all, a);
    // Radius queries, across the regions' edges (x 100, y 0): nearest first, and exactly
    // the voxels a scan of the whole table finds.
    assert!(set.regions().len() >= 4, "{} regions", set.regions().len());
    let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
    for _ in 0..100 {
        let (x, y, r) = (
            rng.random_range(-20.0..140.0),
            rng.random_range(-30.0..30.0),
            rng.random_range(0.5..150.0),
        );
        let hits = set.within(x, y, r).unwrap();
        let mut scan: Vec<(usize, f64)> = set
            .voxels()
            .iter()
            .enumerate()
            .map(|(i, v)| (i, (v.centre[0] as f64 - x).hypot(v.centre[1] as f64 - y)))
            .filter(|(_, d)| *d <= r)
            .collect();
        scan.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        assert_eq!(hits, scan, "query ({x}, {y}) r {r}");
    }
    set.verify_all().unwrap();
    // Writing again over it replaces it whole and leaves no temporary folder.
    write_tileset(&dir, &gaussians[..1000], 1.0, source()).unwrap();
    assert_eq!(TileSet::open(&dir).unwrap().manifest.gaussians, 1000);
    let leftovers: Vec<_> = std::fs::read_dir(dir.parent().unwrap())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with('.'))
        .collect();
    assert!(leftovers.is_empty());
}

/// A tracker's open set keeps serving the map it opened while a rebake is renamed over its
/// folder: the bake writes a new folder and renames it, never a file of the old set in place,
/// so the old files live on under the mapping.
#[test]
fn a_rebake_renamed_over_an_open_set_leaves_it_serving_the_old_map() {
    let (_scratch, dir) = folder("rebake");
    let old = street(3000, 6);
    write_tileset(&dir, &old, 1.0, source()).unwrap();
    let open = TileSet::open(&dir).unwrap();
    let before: Vec<Gaussian> = open.read_all().unwrap();
    let inode =
        |p: &std::path::Path| std::os::unix::fs::MetadataExt::ino(&std::fs::metadata(p).unwrap());
    let file_before = inode(&dir.join("gaussians.bin"));
    write_tileset(&dir, &street(2000, 7), 1.0, source()).unwrap();
    assert_ne!(
        inode(&dir.join("gaussians.bin")),
        file_before,
        "the rebake wrote a new file, not into the old one"
    );
    open.verify_all().unwrap();
    let after = open.read_all().unwrap();
    assert_eq!(after.len(), 3000);
    assert!(before.iter().zip(&after).all(|(a, b)| a.mean == b.mean));
    assert_eq!(TileSet::open(&dir).unwrap().manifest.gaussians, 2000);
}

/// A Gaussian file truncated in place under an open set (what a bake must never do) is an
/// error naming it at the next gather, not a SIGBUS.
#[test]
fn a_file_truncated_under_an_open_set_is_reported_not_a_crash() {
    let (_scratch, dir) = folder("truncated");
    write_tileset(&dir, &street(3000, 9), 1.0, source()).unwrap();
    let open = TileSet::open(&dir).unwrap();
    assert!(open.gaussians_of(0).is_ok());
    let last = open.voxels().len() - 1;
    std::fs::OpenOptions::new()
        .write(true)
        .open(dir.join("gaussians.bin"))
        .unwrap()
        .set_len(1000)
        .unwrap();
    let e = open.gaussians_of(last).unwrap_err().to_string();
    assert!(
        e.contains("gaussians.bin") && e.contains("truncated"),
        "{e}"
    );
    let e = open.verify_all().unwrap_err().to_string();
    assert!(e.contains("truncated"), "the whole-file check too: {e}");
    assert!(open.gaussians_of_each(&[0, last]).is_err());
}

fn flip_byte(path: &std::path::Path, offset: usize) {
    let mut bytes = std::fs::read(path).unwrap();
    bytes[offset] ^= 0x40;
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn corrupted_files_are_refused_by_name() {
    let (_scratch, dir) = folder("bad");
    write_tileset(&dir, &street(5000, 2), 1.0, source()).unwrap();

    // A damaged voxel record is found when a query first touches its region, not at open:
    // voxel 2 is in the first region (x 0-100, y under 0), a query at (110, 5) reads only
    // the last (x 100-200, y over 0).
    flip_byte(&dir.join("voxels.bin"), 32 + 32 * 2 + 4);
    let set = TileSet::open(&dir).unwrap();
    assert!(!set.within(110.0, 5.0, 4.0).unwrap().is_empty());
    let err = set.within(5.0, -5.0, 4.0).err().unwrap().to_string();
    assert!(
        err.contains("voxels.bin") && err.contains("region 0") && err.contains("checksum"),
        "{err}"
    );
    assert!(set.verify_all().is_err());
    drop(set);
    write_tileset(&dir, &street(5000, 2), 1.0, source()).unwrap();
    flip_byte(&dir.join("regions.bin"), 40);
    let err = TileSet::open(&dir).err().unwrap().to_string();
    assert!(
        err.contains("regions.bin") && err.contains("checksum"),
        "{err}"
    );

    write_tileset(&dir, &street(5000, 2), 1.0, source()).unwrap();
    flip_byte(
        &dir.join("gaussians.bin"),
        32 + GAUSSIAN_BYTES as usize * 10 + 4,
    );
    // Opening reads no Gaussian, so it succeeds; the damaged voxel is refused when read.
    let set = TileSet::open(&dir).unwrap();
    let bad: Vec<String> = (0..set.voxels().len())
        .filter_map(|i| set.gaussians_of(i).err())
        .map(|e| e.to_string())
        .collect();
    assert_eq!(bad.len(), 1, "exactly one voxel is damaged");
    assert!(
        bad[0].contains("gaussians.bin") && bad[0].contains("voxel"),
        "{}",
        bad[0]
    );
    assert!(set
        .verify_all()
        .unwrap_err()
        .to_string()
        .contains("gaussians.bin"));
    assert!(set
        .read_all()
        .unwrap_err()
        .to_string()
        .contains("gaussians.bin"));
    drop(set);

    write_tileset(&dir, &street(5000, 2), 1.0, source()).unwrap();
    let g = dir.join("gaussians.bin");
    let bytes = std::fs::read(&g).unwrap();
    std::fs::write(&g, &bytes[..bytes.len() - GAUSSIAN_BYTES as usize]).unwrap();
    let err = TileSet::open(&dir).err().unwrap().to_string();
    assert!(
        err.contains("gaussians.bin") && err.contains("truncated"),
        "{err}"
    );

    write_tileset(&dir, &street(5000, 2), 1.0, source()).unwrap();
    let m = dir.join("manifest.toml");
    let text = std::fs::read_to_string(&m)
        .unwrap()
        .replace("version = 2", "version = 9");
    std::fs::write(&m, text).unwrap();
    let err = TileSet::open(&dir).err().unwrap().to_string();
    assert!(
        err.contains("manifest.toml") && err.contains("version 9"),
        "{err}"
    );

    std::fs::remove_file(&m).unwrap();
    let err = TileSet::open(&dir).err().unwrap().to_string();
    assert!(err.contains("manifest.toml"), "{err}");
}

/// A road sloping 1% along x under a 4 m wall, as a range sensor's points would show it.
fn road_points() -> Vec<[f32; 3]> {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
    let mut p = Vec::new();
    for _ in 0..20_000 {
        let (x, y): (f32, f32) = (rng.random_range(0.0..30.0), rng.random_range(-6.0..6.0));
        p.push([x, y, 0.01 * x + rng.random_range(-0.01..0.01)]);
        p.push([x, 6.0, 0.01 * x + rng.random_range(0.0..4.0)]);
    }
    p
}

#[test]
fn a_road_grid_round_trips_and_a_damaged_one_is_refused_by_name() {
    let (_scratch, dir) = folder("road");
    write_tileset(&dir, &street(3000, 4), 1.0, source()).unwrap();
    assert!(TileSet::open(&dir).unwrap().road().is_none());

    let road = RoadGrid::from_points(&road_points(), 2.0);
    let m = write_road(&dir, &road).unwrap();
    assert_eq!(m.road.as_ref().unwrap().file.name, "road.bin");
    let set = TileSet::open(&dir).unwrap();
    let back = set.road().expect("the road is in the map");
    for (x, y) in [(1.0, 0.0), (15.5, -5.0), (29.0, 3.9)] {
        let z = back.height_at(x, y).expect("a road here");
        assert_eq!(Some(z), road.height_at(x, y));
        assert!((z - 0.01 * x).abs() < 0.015, "({x}, {y}): {z}");
    }
    assert_eq!(back.height_at(-3.0, 0.0), None);
    // The Gaussians are as they were.
    assert_eq!(set.manifest.gaussians, 3000);
    drop(set);

    flip_byte(&dir.join("road.bin"), 32 + 4 * 7);
    let err = TileSet::open(&dir).err().unwrap().to_string();
    assert!(
        err.contains("road.bin") && err.contains("checksum"),
        "{err}"
    );

    write_road(&dir, &road).unwrap();
    let r = dir.join("road.bin");
    let bytes = std::fs::read(&r).unwrap();
    std::fs::write(&r, &bytes[..bytes.len() - 4]).unwrap();
    let err = TileSet::open(&dir).err().unwrap().to_string();
    assert!(
        err.contains("road.bin") && err.contains("truncated"),
        "{err}"
    );
}

#[test]
fn info_checks_and_summarises_a_map() {
    let (_scratch, dir) = folder("info");
    write_tileset(&dir, &street(3000, 3), 1.0, source()).unwrap();
    let run = || {
        std::process::Command::new(env!("CARGO_BIN_EXE_gsreloc"))
            .arg("info")
            .arg("--map")
            .arg(&dir)
            .output()
            .unwrap()
    };
    let ok = run();
    let text = String::from_utf8_lossy(&ok.stdout);
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    assert!(
        text.contains("gaussians:          3000")
            && text.contains("frames 0-349")
            && text.contains("road:               none"),
        "{text}"
    );
    flip_byte(&dir.join("gaussians.bin"), 40);
    let bad = run();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("gaussians.bin"));
}

#[test]
fn a_signed_set_verifies_and_any_flipped_byte_or_missing_signature_is_refused_by_name() {
    use gsreloc::map::signature::{generate, read_signing_key, sign, verify, SIGNATURE_FILE};
    let (_scratch, dir) = folder("signed");
    write_tileset(&dir, &street(2000, 8), 1.0, source()).unwrap();
    write_road(&dir, &RoadGrid::from_points(&road_points(), 2.0)).unwrap();
    let keys = dir.parent().unwrap();
    let public = generate(&keys.join("k.key"), &keys.join("k.pub")).unwrap();
    assert!(
        generate(&keys.join("k.key"), &keys.join("other.pub")).is_err(),
        "an existing key file is never overwritten"
    );
    let secret = read_signing_key(&keys.join("k.key")).unwrap();
    let mode = std::os::unix::fs::PermissionsExt::mode(
        &std::fs::metadata(keys.join("k.key")).unwrap().permissions(),
    );
    assert_eq!(mode & 0o777, 0o600);
    let e = verify(&dir, &public).unwrap_err();
    assert!(
        e.contains(SIGNATURE_FILE) && e.contains("not signed"),
        "{e}"
    );
    sign(&dir, &secret).unwrap();
    verify(&dir, &public).unwrap();
    for file in ["manifest.toml", "voxels.bin", "gaussians.bin", "road.bin"] {
        let p = dir.join(file);
        let original = std::fs::read(&p).unwrap();
        flip_byte(&p, original.len() / 2);
        let e = verify(&dir, &public).unwrap_err();
        assert!(e.contains(file) && e.contains("changed"), "{file}: {e}");
        std::fs::write(&p, &original).unwrap();
    }
    verify(&dir, &public).unwrap();
    std::fs::write(dir.join("extra.bin"), b"x").unwrap();
    let e = verify(&dir, &public).unwrap_err();
    assert!(e.contains("extra.bin") && e.contains("not covered"), "{e}");
    std::fs::remove_file(dir.join("extra.bin")).unwrap();
    let other = generate(&keys.join("o.key"), &keys.join("o.pub")).unwrap();
    let e = verify(&dir, &other).unwrap_err();
    assert!(
        e.contains(SIGNATURE_FILE) && e.contains("does not verify"),
        "{e}"
    );
    let sig = dir.join(SIGNATURE_FILE);
    let text = std::fs::read_to_string(&sig).unwrap();
    std::fs::write(&sig, text.replacen("signature = \"", "signature = \"0", 1)).unwrap();
    assert!(verify(&dir, &public).unwrap_err().contains(SIGNATURE_FILE));
}
