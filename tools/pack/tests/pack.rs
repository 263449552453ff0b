//! gsreloc-pack end to end on the small synthetic town: it writes a tile set that opens and
//! renders, and a run killed midway leaves no map under the target name.

use std::path::PathBuf;
use std::process::Command;
use std::sync::OnceLock;

fn dataset() -> &'static PathBuf {
    static ONCE: OnceLock<PathBuf> = OnceLock::new();
    ONCE.get_or_init(|| {
        // Under cargo's scratch folder for integration tests, by a fixed name: a static is
        // never dropped, so a folder named by the process would be left behind by every run;
        // this one is made again by the next.
        let root = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("pack-test-data");
        let _ = std::fs::remove_dir_all(&root);
        let town =
            gsreloc_synth::dataset::Town::new(gsreloc_synth::dataset::SynthConfig::small_preset());
        gsreloc_synth::dataset::write_dataset(&town, &root, false).unwrap();
        root
    })
}

#[test]
fn pack_writes_a_map_that_opens_and_reports_held_out_quality() {
    let scratch = gsreloc::scratch::ScratchDir::new("pack-test-map").unwrap();
    let out = scratch.join("map");
    let run = Command::new(env!("CARGO_BIN_EXE_gsreloc-pack"))
        .arg("--dataset")
        .arg(dataset())
        .arg("--out")
        .arg(&out)
        .args([
            "--voxel",
            "0.1",
            "--iterations",
            "5",
            "--train-downsample",
            "2",
        ])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(
        text.contains("5 iterations each")
            && text.contains("PSNR median")
            && text.contains("iterations/s"),
        "{text}"
    );
    let set = gsreloc::map::TileSet::open(&out).unwrap();
    set.verify_all().unwrap();
    assert!(
        set.manifest.gaussians > 1000,
        "{} Gaussians",
        set.manifest.gaussians
    );
    assert_eq!(set.manifest.source.frames, "0-39");
}

/// gsreloc-pack on the small town into `out`, with the voxel and size of the tests below.
fn run_pack(out: &std::path::Path, extra: &[&str]) -> std::process::Output {
    run_pack_voxel(out, "0.15", extra)
}

/// The same with the cloud's voxel edge `voxel` (metres): the smaller, the larger the map.
fn run_pack_voxel(out: &std::path::Path, voxel: &str, extra: &[&str]) -> std::process::Output {
    pack_command(out, voxel).args(extra).output().unwrap()
}

fn pack_command(out: &std::path::Path, voxel: &str) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_gsreloc-pack"));
    c.arg("--dataset")
        .arg(dataset())
        .arg("--out")
        .arg(out)
        .args(["--voxel", voxel, "--train-downsample", "4"]);
    c
}

/// The run's standard output; a failed run fails the test with its standard error.
fn succeeded(run: &std::process::Output) -> String {
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    String::from_utf8_lossy(&run.stdout).into_owned()
}

fn gaussians_packed(name: &str, extra: &[&str]) -> (u64, String) {
    let out = std::env::temp_dir().join(format!("gsreloc-pack-{name}-{}", std::process::id()));
    let text = succeeded(&run_pack(&out, extra));
    let set = gsreloc::map::TileSet::open(&out).unwrap();
    let _ = std::fs::remove_dir_all(&out);
    (set.manifest.gaussians, text)
}

#[test]
fn submaps_partition_the_gaussians_without_loss_or_duplicates() {
    // Without densification, training on submaps changes no count: every Gaussian is owned
    // by exactly one stretch, and the margins return untouched.
    let (untrained, _) = gaussians_packed("untrained", &["--iterations", "0"]);
    let (trained, text) = gaussians_packed(
        "submaps",
        &[
            "--iterations",
            "2",
            "--submap-length",
            "12",
            "--overlap",
            "4",
            "--densify-from",
            "1000",
        ],
    );
    let submaps = text
        .lines()
        .filter(|l| l.trim_start().starts_with("submap "))
        .count();
    assert!(submaps >= 2, "{text}");
    assert_eq!(trained, untrained, "{text}");
}

#[test]
fn a_pack_killed_midway_leaves_no_map() {
    let out = std::env::temp_dir().join(format!("gsreloc-pack-test-killed-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let mut child = Command::new(env!("CARGO_BIN_EXE_gsreloc-pack"))
        .arg("--dataset")
        .arg(dataset())
        .arg("--out")
        .arg(&out)
        .args(["--voxel", "0.1", "--iterations", "100000"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_secs(4));
    // Still running, so the kill lands midway (it trains for far longer than this).
    assert!(
        child.try_wait().unwrap().is_none(),
        "the pack ended before it could be killed"
    );
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(!out.exists(), "a killed pack left {}", out.display());
}

#[test]
fn a_further_pass_starts_from_a_baked_map_and_keeps_its_gaussians() {
    let dir =
        |n: &str| std::env::temp_dir().join(format!("gsreloc-pack-{n}-{}", std::process::id()));
    let (base, further) = (dir("base"), dir("further"));
    succeeded(&run_pack(&base, &["--iterations", "0"]));
    let from = base.to_str().unwrap();
    let text = succeeded(&run_pack(
        &further,
        &[
            "--from-map",
            from,
            "--iterations",
            "0",
            "--fine-iterations",
            "3",
            "--fine-downsample",
            "2",
        ],
    ));
    assert!(
        text.contains("from the map") && text.contains("3 iterations each"),
        "{text}"
    );
    let read = |d: &PathBuf| gsreloc::map::TileSet::open(d).unwrap().read_all().unwrap();
    let (a, b) = (read(&base), read(&further));
    assert_eq!(a.len(), b.len(), "no densification in the further pass");
    let colours = |g: &[gsreloc::splat::Gaussian]| {
        let mut c: Vec<[u32; 3]> = g.iter().map(|g| g.colour.map(f32::to_bits)).collect();
        c.sort();
        c
    };
    assert_ne!(
        colours(&a),
        colours(&b),
        "three iterations changed no colour"
    );
    // A missing map is an error that names it.
    let missing = dir("missing");
    let run = run_pack(
        &further,
        &["--from-map", missing.to_str().unwrap(), "--iterations", "0"],
    );
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(
        !run.status.success() && err.contains("gsreloc-pack-missing"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&base);
    let _ = std::fs::remove_dir_all(&further);
}

#[test]
fn the_road_grid_comes_from_the_lidar_and_can_be_added_to_a_baked_map() {
    let dir =
        |n: &str| std::env::temp_dir().join(format!("gsreloc-pack-{n}-{}", std::process::id()));
    let map = dir("road");
    let text = succeeded(&run_pack(&map, &["--iterations", "0"]));
    assert!(text.contains("road.bin: road grid of"), "{text}");
    // The rig rides its camera 1.6 m over the road: the grid under each camera says so.
    let manifest = gsreloc::data::manifest::Manifest::read(dataset()).unwrap();
    let drive =
        gsreloc::data::kitti360::Kitti360::open(dataset(), &manifest.sequence, None).unwrap();
    let road_under = |set: &gsreloc::map::TileSet| -> Vec<f64> {
        let road = set.road().expect("a road grid in the map");
        drive
            .frames
            .iter()
            .take(40)
            .map(|f| {
                let c = f.cam_to_world.centre();
                c.z - 1.6 - road.height_at(c.x, c.y).expect("a road under the camera")
            })
            .collect()
    };
    let set = gsreloc::map::TileSet::open(&map).unwrap();
    for e in road_under(&set) {
        assert!(e.abs() < 0.03, "the camera {e} m off 1.6 m over the road");
    }
    let before = set.read_all().unwrap();
    drop(set);
    // Rebuilt on its own, the grid replaces the old one and leaves every Gaussian as it was.
    let text = succeeded(&run_pack(&map, &["--road-only"]));
    assert!(text.contains("road grid of"), "{text}");
    let set = gsreloc::map::TileSet::open(&map).unwrap();
    assert_eq!(set.read_all().unwrap(), before);
    assert_eq!(road_under(&set).len(), 40);
    // No map at --out: an error that names it.
    let missing = dir("road-missing");
    let run = run_pack(&missing, &["--road-only"]);
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(
        !run.status.success() && err.contains("gsreloc-pack-road-missing"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&map);
}

/// The hidden folders beside `out` that bakes stage their sets in (`.NAME.tmp-PID`).
fn staged_beside(out: &std::path::Path) -> Vec<PathBuf> {
    let prefix = format!(".{}.tmp-", out.file_name().unwrap().to_string_lossy());
    std::fs::read_dir(out.parent().unwrap())
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
        .map(|e| e.path())
        .collect()
}

/// The set at `out` opens, every checksum holds and it has its road: a whole map, the
/// Gaussian count says which.
fn whole_map(out: &std::path::Path) -> u64 {
    let set = gsreloc::map::TileSet::open(out).unwrap();
    set.verify_all().unwrap();
    assert!(set.road().is_some(), "{} lost its road", out.display());
    set.manifest.gaussians
}

/// SIGKILL at four points of a bake's write over an older map: as soon as its staged folder
/// appears, and as soon as the Gaussians, the manifest and the road appear in it (the
/// parent polls the folder and kills the moment it sees the file). Each time the folder
/// holds the old map or the new one, whole, never a mix; the staged half a kill leaves is
/// removed by the next bake.
#[test]
fn a_pack_killed_while_it_writes_leaves_the_old_map_or_the_new() {
    use std::io::BufRead;
    let out = std::env::temp_dir().join(format!("gsreloc-pack-kill-write-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    succeeded(&run_pack_voxel(&out, "0.08", &["--iterations", "0"]));
    let new = whole_map(&out);
    succeeded(&run_pack(&out, &["--iterations", "0"]));
    let old = whole_map(&out);
    assert_ne!(old, new);
    let (mut kept_old, mut in_place, mut mid_write) = (0, 0, 0);
    for file in ["", "gaussians.bin", "manifest.toml", "road.bin"] {
        let mut child = pack_command(&out, "0.08")
            .args(["--iterations", "0"])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let staged = out.with_file_name(format!(
            ".{}.tmp-{}",
            out.file_name().unwrap().to_string_lossy(),
            child.id()
        ));
        let mut lines = std::io::BufReader::new(child.stderr.take().unwrap()).lines();
        while let Some(Ok(line)) = lines.next() {
            if line.starts_with("writing the tile set") {
                break;
            }
        }
        // The write is milliseconds long: poll for the file, give up after 10 s.
        let until = std::time::Instant::now() + std::time::Duration::from_secs(10);
        while !staged.join(file).exists() && std::time::Instant::now() < until {
            std::hint::spin_loop();
        }
        child.kill().unwrap();
        child.wait().unwrap();
        mid_write += staged.exists() as u32;
        match whole_map(&out) {
            n if n == old => kept_old += 1,
            n if n == new => {
                in_place += 1;
                // The next kill's bake starts from the old map again.
                succeeded(&run_pack(&out, &["--iterations", "0"]));
            }
            n => panic!("{n} Gaussians: neither the old map ({old}) nor the new ({new})"),
        }
    }
    println!(
        "killed while writing: {kept_old} left the old map, {in_place} the new; {mid_write} a staged half"
    );
    assert!(
        mid_write >= 1 && kept_old >= 1,
        "no kill landed inside the write"
    );
    succeeded(&run_pack(&out, &["--iterations", "0"]));
    assert!(staged_beside(&out).is_empty(), "{:?}", staged_beside(&out));
    let _ = std::fs::remove_dir_all(&out);
}

/// A bake onto a full disk (a tmpfs too small for the new map): a clear error naming the
/// file and the cause, the old map whole, nothing staged left behind. Mounting needs root
/// (CAP_SYS_ADMIN), which the CI machine has; elsewhere the test says so and passes.
#[test]
fn a_pack_onto_a_full_disk_fails_clearly_and_leaves_the_old_map() {
    let mnt = std::env::temp_dir().join(format!("gsreloc-pack-full-{}", std::process::id()));
    std::fs::create_dir_all(&mnt).unwrap();
    // Room for the small map and a little more, not for the large one (see the sizes below).
    let mounted = Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=6m", "tmpfs"])
        .arg(&mnt)
        .status()
        .is_ok_and(|s| s.success());
    if !mounted {
        println!("skipped: mounting a tmpfs needs root (CAP_SYS_ADMIN)");
        return;
    }
    struct Unmount(PathBuf);
    impl Drop for Unmount {
        fn drop(&mut self) {
            let _ = Command::new("umount").arg(&self.0).status();
            let _ = std::fs::remove_dir(&self.0);
        }
    }
    let _unmount = Unmount(mnt.clone());
    let out = mnt.join("town");
    succeeded(&run_pack(&out, &["--iterations", "0"]));
    let old = whole_map(&out);
    let run = run_pack_voxel(&out, "0.04", &["--iterations", "0"]);
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success(), "the large map fitted: {err}");
    assert!(
        err.contains("No space left on device") && err.contains(".town.tmp-"),
        "{err}"
    );
    assert_eq!(whole_map(&out), old);
    assert!(staged_beside(&out).is_empty(), "{:?}", staged_beside(&out));
}

fn pack(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_gsreloc-pack"))
        .args(args)
        .output()
        .unwrap()
}

fn failed_naming(run: &std::process::Output, names: &[&str]) {
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success(), "it succeeded: {err}");
    for n in names {
        assert!(err.contains(n), "{n:?} not in: {err}");
    }
}

/// The bake as a job array: plan, one `train` per job (the index from Slurm's variable for
/// one of them), merge. The merged map is the one-process bake's within the float
/// tolerance of two runs of one bake (`gsreloc-pack compare`), and merge refuses a
/// missing, duplicated or foreign shard, naming it.
#[test]
fn a_sharded_bake_merges_to_the_unsharded_map_and_refuses_bad_shards() {
    let root = std::env::temp_dir().join(format!("gsreloc-pack-shards-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(&root).unwrap();
    let p = |n: &str| root.join(n).to_str().unwrap().to_string();
    let data = dataset().to_str().unwrap().to_string();
    let bake = |seed: &str| {
        vec![
            "--dataset".to_string(),
            data.clone(),
            "--voxel".into(),
            "0.15".into(),
            "--train-downsample".into(),
            "4".into(),
            "--iterations".into(),
            "10".into(),
            "--submap-length".into(),
            "20".into(),
            "--overlap".into(),
            "4".into(),
            "--seed".into(),
            seed.into(),
        ]
    };
    let with = |head: &[&str], args: Vec<String>, tail: &[&str]| {
        let mut v: Vec<String> = head.iter().map(|s| s.to_string()).collect();
        v.extend(args);
        v.extend(tail.iter().map(|s| s.to_string()));
        v
    };
    let run = |v: Vec<String>| pack(&v.iter().map(String::as_str).collect::<Vec<_>>());
    let whole = p("whole");
    succeeded(&run(with(&[], bake("7"), &["--out", &whole])));
    let plan = p("plan.json");
    let text = succeeded(&run(with(&["plan"], bake("7"), &["--out", &plan])));
    let jobs = text
        .lines()
        .filter(|l| l.trim_start().starts_with("job "))
        .count();
    assert!(jobs >= 3, "{text}");
    // The job array's size, as pack.sbatch asks for it.
    let counted = succeeded(&run(vec!["jobs".into(), plan.clone()]));
    assert_eq!(counted.trim(), jobs.to_string());
    let shard = |i: usize| p(&format!("shards/{i}"));
    std::fs::create_dir_all(root.join("shards")).unwrap();
    for i in 0..jobs {
        let mut c = Command::new(env!("CARGO_BIN_EXE_gsreloc-pack"));
        c.args(["train", "--plan", &plan, "--out", &shard(i)]);
        if i == 0 {
            c.env("SLURM_ARRAY_TASK_ID", "0");
        } else {
            c.args(["--job", &i.to_string()]);
        }
        let text = succeeded(&c.output().unwrap());
        assert!(text.contains(&format!("job {i} of plan")), "{text}");
    }
    let shards: Vec<String> = (0..jobs).map(shard).collect();
    let merged = p("merged");
    let merge = |out: &str, dirs: &[String]| {
        let mut v = vec![
            "merge".to_string(),
            "--plan".into(),
            plan.clone(),
            "--out".into(),
        ];
        v.push(out.into());
        v.extend(dirs.iter().cloned());
        run(v)
    };
    let text = succeeded(&merge(&merged, &shards));
    assert!(text.contains("PSNR median"), "{text}");
    let text = succeeded(&pack(&["compare", &whole, &merged]));
    assert!(text.contains("within the tolerance"), "{text}");
    // A missing shard, a shard twice, a shard of another plan: refused, named, nothing written.
    let refused = p("refused");
    failed_naming(&merge(&refused, &shards[1..]), &["job 0"]);
    let mut twice = shards.clone();
    twice.push(shards[1].clone());
    failed_naming(&merge(&refused, &twice), &[&shards[1], "both job 1"]);
    let other_plan = p("other.json");
    succeeded(&run(with(&["plan"], bake("8"), &["--out", &other_plan])));
    let foreign = p("foreign");
    let mut c = Command::new(env!("CARGO_BIN_EXE_gsreloc-pack"));
    c.args([
        "train",
        "--plan",
        &other_plan,
        "--job",
        "1",
        "--out",
        &foreign,
    ]);
    succeeded(&c.output().unwrap());
    let mut mixed = shards.clone();
    mixed[1] = foreign.clone();
    failed_naming(&merge(&refused, &mixed), &[&foreign, "not of"]);
    assert!(!root.join("refused").exists());
    // Another seed trains another map: compare tells them apart.
    let seeded = p("seed8");
    succeeded(&run(with(&[], bake("8"), &["--out", &seeded])));
    failed_naming(
        &pack(&["compare", &whole, &seeded]),
        &["beyond the tolerance"],
    );
    let _ = std::fs::remove_dir_all(&root);
}

/// A set of format version 1 is refused with a message that says how to convert it, and
/// `gsreloc-pack convert` makes it one of this version with the same Gaussians and road.
#[test]
fn a_version_1_set_is_refused_and_converts_with_its_gaussians() {
    let root = std::env::temp_dir().join(format!("gsreloc-pack-convert-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(&root).unwrap();
    let (new, old, back) = (root.join("new"), root.join("old"), root.join("back"));
    succeeded(&run_pack(&new, &["--iterations", "0"]));
    let before = gsreloc::map::TileSet::open(&new)
        .unwrap()
        .read_all()
        .unwrap();
    // Version 1 as it was: the same Gaussian file but for its header's version word, the
    // manifest without the region index.
    std::fs::create_dir_all(&old).unwrap();
    let mut g = std::fs::read(new.join("gaussians.bin")).unwrap();
    g[8..12].copy_from_slice(&1u32.to_le_bytes());
    std::fs::write(old.join("gaussians.bin"), &g).unwrap();
    let mut road = std::fs::read(new.join("road.bin")).unwrap();
    road[8..12].copy_from_slice(&1u32.to_le_bytes());
    std::fs::write(old.join("road.bin"), &road).unwrap();
    let mut m: toml::Table = std::fs::read_to_string(new.join("manifest.toml"))
        .unwrap()
        .parse()
        .unwrap();
    m.insert("version".into(), 1.into());
    for k in ["region_size", "region_file", "regions"] {
        m.remove(k);
    }
    let crc = |b: &[u8]| toml::Value::Integer(crc32fast::hash(b) as i64);
    m["gaussian_file"]["crc32"] = crc(&g);
    m["road"]["file"]["crc32"] = crc(&road);
    std::fs::write(old.join("manifest.toml"), m.to_string()).unwrap();
    let e = gsreloc::map::TileSet::open(&old).err().unwrap().to_string();
    assert!(
        e.contains("version 1") && e.contains("gsreloc-pack convert"),
        "{e}"
    );
    let text = succeeded(&pack(&[
        "convert",
        "--map",
        old.to_str().unwrap(),
        "--out",
        back.to_str().unwrap(),
    ]));
    assert!(
        text.contains("regions of 100 m") && text.contains("its road"),
        "{text}"
    );
    let set = gsreloc::map::TileSet::open(&back).unwrap();
    assert_eq!(set.read_all().unwrap(), before);
    assert!(set.road().is_some());
    // The old set is left as it was.
    assert_eq!(std::fs::read(old.join("gaussians.bin")).unwrap(), g);
    let _ = std::fs::remove_dir_all(&root);
}
