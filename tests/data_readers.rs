//! The dataset readers against files in the official line formats, and their errors on bad
//! input.

use std::path::{Path, PathBuf};

use gsreloc::data::kitti360::{read_velodyne, write_velodyne, Kitti360};
use gsreloc::data::rgbd::RgbdDataset;
use gsreloc::data::{image, tum};
use gsreloc::geom::kitti360::cam0_to_world;
use gsreloc::scratch::ScratchDir;

const SEQ: &str = "2013_05_28_drive_0000_sync";

// Lines as KITTI-360 publishes them (calibration of 2013-05-28).
const PERSPECTIVE: &str = "\
calib_time: 09-Jan-2012 13:57:47
S_00: 1.392000e+03 5.120000e+02
K_00: 7.880000e+02 0.000000e+00 6.870000e+02 0.000000e+00 7.860000e+02 3.170000e+02 0.000000e+00 0.000000e+00 1.000000e+00
D_00: -3.447000e-01 1.580000e-01 1.000000e-03 -2.000000e-04 -3.500000e-02
R_00: 1.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00
T_00: 2.573699e-16 -1.059758e-16 1.614870e-16
S_rect_00: 1.408000e+03 3.760000e+02
R_rect_00: 0.999974 -0.007141 -0.000089 0.007141 0.999969 -0.003247 0.000112 0.003247 0.999995
P_rect_00: 5.525543e+02 0.000000e+00 6.820495e+02 0.000000e+00 0.000000e+00 5.525543e+02 2.387695e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
";
const CAM_TO_POSE: &str = "\
image_00: 0.0371783278 -0.0986182135 0.9944306009 1.5752681039 0.9992675562 -0.0053553387 -0.0379952239 0.0043914093 0.0090672279 0.9951109327 0.0983468786 -0.6500000000
image_01: 0.0194000864 -0.1051529641 0.9942668106 1.5977241400 0.9997374956 -0.0100836652 -0.0205732716 0.5981494900 0.0121891942 0.9944049345 0.1049297370 -0.6488433108
";
const CAM_TO_VELO: &str = "0.04307104361 -0.08829286498 0.995162929 0.8043914418 -0.999004371 0.007784614041 0.04392796942 0.2993489574 -0.01162548558 -0.9960641394 -0.08786966659 -0.1770225824\n";
const POSES: &str = "\
3 0.992428 0.122772 -0.006013 2.380143 -0.122731 0.992406 0.007159 -1.079620 0.006847 -0.006367 0.999956 0.034130
5 0.992450 0.122585 -0.006335 2.794413 -0.122544 0.992432 0.007106 -1.130661 0.007158 -0.006276 0.999955 0.035023
6 0.992483 0.122348 -0.005797 3.001203 -0.122310 0.992462 0.007226 -1.156114 0.006637 -0.006463 0.999957 0.035578
";
const TIMESTAMPS: &str = "\
2013-05-28 08:46:02.885700346
2013-05-28 08:46:02.989588708
2013-05-28 08:46:03.093537564
2013-05-28 08:46:03.197549839
2013-05-28 08:46:03.301490096
2013-05-28 08:46:03.405510528
2013-05-28 08:46:03.509481034
";

/// A dataset root in a scratch folder, removed when the test ends.
fn root(name: &str) -> ScratchDir {
    ScratchDir::new(&format!("readers-{name}")).unwrap()
}

fn put(root: &Path, rel: &str, text: &str) {
    let p = root.join(rel);
    std::fs::create_dir_all(p.parent().unwrap()).unwrap();
    std::fs::write(p, text).unwrap();
}

fn official(name: &str) -> ScratchDir {
    let r = root(name);
    put(&r, "calibration/perspective.txt", PERSPECTIVE);
    put(&r, "calibration/calib_cam_to_pose.txt", CAM_TO_POSE);
    put(&r, "calibration/calib_cam_to_velo.txt", CAM_TO_VELO);
    put(&r, &format!("data_poses/{SEQ}/poses.txt"), POSES);
    put(
        &r,
        &format!("data_2d_raw/{SEQ}/image_00/timestamps.txt"),
        TIMESTAMPS,
    );
    r
}

#[test]
fn kitti360_calibration_poses_and_timestamps_read_as_published() {
    let r = official("ok");
    let d = Kitti360::open(&r, SEQ, None).unwrap();
    let cam = d.camera();
    assert_eq!((cam.width, cam.height), (1408, 376));
    assert!(
        (cam.fx - 552.5543).abs() < 1e-9
            && (cam.cx - 682.5495).abs() < 1e-9
            && (cam.cy - 239.2695).abs() < 1e-9
    );
    assert!((d.calibration.cam_to_pose.translation().x - 1.5752681039).abs() < 1e-12);
    assert!((d.calibration.cam_to_velo.translation().y - 0.2993489574).abs() < 1e-9);
    // Frames come from poses.txt: 4 has no pose and is skipped.
    let idx: Vec<u32> = d.frames.iter().map(|f| f.index).collect();
    assert_eq!(idx, [3, 5, 6]);
    assert!((d.frames[0].imu_to_world.translation().x - 2.380143).abs() < 1e-12);
    // Without cam0_to_world.txt the camera pose is the calibration chain.
    let f = &d.frames[1];
    let chain = cam0_to_world(
        &f.imu_to_world,
        &d.calibration.cam_to_pose,
        &d.calibration.r_rect_00,
    );
    assert!(
        (chain.0.to_matrix() - f.cam_to_world.0.to_matrix())
            .abs()
            .max()
            < 1e-12
    );
    // Timestamps by frame index: line 4 (0-based 3) belongs to frame 3.
    let t3 = d.frames[0].image_timestamp.unwrap();
    let t5 = d.frames[1].image_timestamp.unwrap();
    assert!((t3 - 1_369_730_763.197_549_8).abs() < 1e-5, "{t3}");
    assert!((t5 - t3 - 0.207960689).abs() < 1e-5, "{}", t5 - t3);
    // A range keeps only its frames.
    let sub = Kitti360::open(&r, SEQ, Some(5..=6)).unwrap();
    assert_eq!(sub.frames.len(), 2);
}

#[test]
fn cam0_to_world_file_is_preferred_when_present() {
    let r = official("cam0");
    let d = Kitti360::open(&r, SEQ, None).unwrap();
    let mut line = String::from("5");
    let m = d.frames[1].cam_to_world.0.to_matrix();
    for i in 0..4 {
        for j in 0..4 {
            line.push_str(&format!(
                " {}",
                m[(i, j)] + if i == 0 && j == 3 { 0.25 } else { 0.0 }
            ));
        }
    }
    put(
        &r,
        &format!("data_poses/{SEQ}/cam0_to_world.txt"),
        &(line + "\n"),
    );
    let d2 = Kitti360::open(&r, SEQ, None).unwrap();
    let moved = d2.frames[1].cam_to_world.centre().x - d.frames[1].cam_to_world.centre().x;
    assert!(
        (moved - 0.25).abs() < 1e-12,
        "the file's pose is used, {moved}"
    );
}

#[test]
fn velodyne_bins_round_trip_and_bad_lengths_are_errors() {
    let r = root("velo");
    std::fs::create_dir_all(&r).unwrap();
    let pts = vec![[1.0f32, -2.0, 0.5, 0.25], [10.0, 3.0, -1.5, 0.9]];
    let p = r.join("0000000000.bin");
    write_velodyne(&p, &pts).unwrap();
    assert_eq!(read_velodyne(&p).unwrap(), pts);
    std::fs::write(&p, [0u8; 20]).unwrap();
    let err = read_velodyne(&p).unwrap_err().to_string();
    assert!(
        err.contains("0000000000.bin") && err.contains("20 bytes"),
        "{err}"
    );
}

#[test]
fn a_missing_file_names_its_path() {
    let r = official("missing");
    std::fs::remove_file(r.join("calibration/calib_cam_to_velo.txt")).unwrap();
    let err = Kitti360::open(&r, SEQ, None).err().unwrap().to_string();
    assert!(err.contains("calibration/calib_cam_to_velo.txt"), "{err}");
    let r = official("missing2");
    let d = Kitti360::open(&r, SEQ, None).unwrap();
    let err = d.load_image(3).unwrap_err().to_string();
    assert!(err.contains("data_rect/0000000003.png"), "{err}");
    let err = d.load_scan(3).unwrap_err().to_string();
    assert!(err.contains("velodyne_points/data/0000000003.bin"), "{err}");
}

#[test]
fn a_malformed_pose_line_names_its_line() {
    let r = official("badpose");
    let mut lines: Vec<&str> = POSES.lines().collect();
    let short = "5 0.992450 0.122585 -0.006335 2.794413 -0.122544 0.992432 0.007106 -1.130661 0.007158 -0.006276 0.999955";
    lines[1] = short;
    put(
        &r,
        &format!("data_poses/{SEQ}/poses.txt"),
        &lines.join("\n"),
    );
    let err = Kitti360::open(&r, SEQ, None).err().unwrap().to_string();
    assert!(
        err.contains("poses.txt:2:") && err.contains("expected 12 numbers, found 11"),
        "{err}"
    );
    lines[1] = "5 0.99 x 0 0 0 1 0 0 0 0 1 0";
    put(
        &r,
        &format!("data_poses/{SEQ}/poses.txt"),
        &lines.join("\n"),
    );
    let err = Kitti360::open(&r, SEQ, None).err().unwrap().to_string();
    assert!(
        err.contains("poses.txt:2:") && err.contains("`x` is not a finite number"),
        "{err}"
    );
    lines[1] = "5 2 0 0 0 0 1 0 0 0 0 1 0";
    put(
        &r,
        &format!("data_poses/{SEQ}/poses.txt"),
        &lines.join("\n"),
    );
    let err = Kitti360::open(&r, SEQ, None).err().unwrap().to_string();
    assert!(
        err.contains("poses.txt:2:") && err.contains("not a rotation"),
        "{err}"
    );
}

#[test]
fn an_image_of_the_wrong_size_is_an_error() {
    let r = official("size");
    let d = Kitti360::open(&r, SEQ, None).unwrap();
    std::fs::create_dir_all(d.image_path(3).parent().unwrap()).unwrap();
    image::write_rgb_png(&d.image_path(3), &image::RgbImage::new(16, 8)).unwrap();
    let err = d.load_image(3).unwrap_err().to_string();
    assert!(
        err.contains("0000000003.png") && err.contains("16x8, expected 1408x376"),
        "{err}"
    );
    std::fs::write(d.image_path(5), b"not a png").unwrap();
    let err = d.load_image(5).unwrap_err().to_string();
    assert!(
        err.contains("0000000005.png") && err.contains("decode"),
        "{err}"
    );
}

#[test]
fn a_bad_timestamp_names_its_line() {
    let r = official("ts");
    put(
        &r,
        &format!("data_2d_raw/{SEQ}/image_00/timestamps.txt"),
        "2013-05-28 08:46:02.885700346\n2013-05-28 08:61:02.9\n",
    );
    let err = Kitti360::open(&r, SEQ, None).err().unwrap().to_string();
    assert!(err.contains("timestamps.txt:2:"), "{err}");
}

#[test]
fn tum_files_round_trip_and_reject_bad_quaternions() {
    let r = root("tum");
    std::fs::create_dir_all(&r).unwrap();
    let d = Kitti360::open(&official("tum-src"), SEQ, None).unwrap();
    let poses: Vec<tum::Stamped> = d
        .frames
        .iter()
        .map(|f| tum::Stamped {
            timestamp: f.image_timestamp.unwrap(),
            pose: f.cam_to_world,
        })
        .collect();
    let p = r.join("gt.tum");
    tum::write(&p, &poses).unwrap();
    let back = tum::read(&p).unwrap();
    for (a, b) in poses.iter().zip(&back) {
        assert!((a.timestamp - b.timestamp).abs() < 1e-9);
        assert!((a.pose.0.to_matrix() - b.pose.0.to_matrix()).abs().max() < 1e-12);
    }
    std::fs::write(&p, "# header\n1.0 0 0 0 0 0 0 2\n").unwrap();
    let err = tum::read(&p).unwrap_err().to_string();
    assert!(err.contains("gt.tum:2:") && err.contains("norm"), "{err}");
}

fn chess() -> PathBuf {
    gsreloc::assets::chess_subset()
}

#[test]
fn seven_scenes_reads_real_frames() {
    let d = RgbdDataset::open(&chess(), None).unwrap();
    // The committed subset: every second frame of 0-80.
    assert_eq!(d.frames.len(), 41);
    assert_eq!((d.camera.width, d.camera.height), (640, 480));
    assert!((d.camera.fx - 585.0).abs() < 1e-9 && (d.camera.cx - 320.5).abs() < 1e-9);
    let img = d.load_color(0).unwrap();
    assert_eq!(img.data.len(), 640 * 480 * 3);
    let pts = d.depth_points(0, 8).unwrap();
    assert!(pts.len() > 3000, "{} depth points", pts.len());
    let mut z: Vec<f64> = pts.iter().map(|p| p.z).collect();
    z.sort_by(f64::total_cmp);
    let median = z[z.len() / 2];
    assert!(
        (0.5..3.0).contains(&median),
        "median depth {median} m in a tabletop scene"
    );
    // Consecutive frames are centimetres apart, as a hand-held camera moves.
    let step = (d.frames[1].cam_to_world.centre() - d.frames[0].cam_to_world.centre()).norm();
    assert!(step < 0.1, "{step}");
    let sub = RgbdDataset::open(&chess(), Some(0..=38)).unwrap();
    assert_eq!(sub.frames.len(), 20);
}

#[test]
fn seven_scenes_bad_input_is_an_error() {
    let r = root("rgbd");
    std::fs::create_dir_all(&r).unwrap();
    let err = RgbdDataset::open(&r, None).err().unwrap().to_string();
    assert!(err.contains("camera-intrinsics.txt"), "{err}");
    std::fs::copy(
        chess().join("camera-intrinsics.txt"),
        r.join("camera-intrinsics.txt"),
    )
    .unwrap();
    std::fs::copy(
        chess().join("frame-000000.color.jpg"),
        r.join("frame-000000.color.jpg"),
    )
    .unwrap();
    std::fs::write(
        r.join("frame-000000.pose.txt"),
        "1 0 0 0\n0 1 0 0\n0 0 1\n0 0 0 1\n",
    )
    .unwrap();
    let err = RgbdDataset::open(&r, None).err().unwrap().to_string();
    assert!(err.contains("frame-000000.pose.txt:3:"), "{err}");
    std::fs::write(
        r.join("frame-000000.pose.txt"),
        "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n",
    )
    .unwrap();
    let d = RgbdDataset::open(&r, None).unwrap();
    let err = d.load_depth(0).unwrap_err().to_string();
    assert!(err.contains("frame-000000.depth.png"), "{err}");
    image::write_gray_png(&d.depth_path(0), &image::GrayImage::new(640, 480)).unwrap();
    let err = d.load_depth(0).unwrap_err().to_string();
    assert!(err.contains("16-bit"), "{err}");
}
