//! The NCC kernel against its CPU reference, on lavapipe.

mod common;

use common::{small_arena, test_gpu};
use gsreloc::loc::ncc::{ncc_cpu, ncc_shifted, structured_images, GpuNcc, ShiftedNcc};

fn compare(width: u32, height: u32, k: u32, seed: u64) {
    let t = test_gpu(small_arena());
    let mut ncc = GpuNcc::new(&t.gpu, &t.arena, width, height, k).unwrap();
    let query = structured_images(seed, width, height, 1);
    let mut batch = structured_images(seed + 1, width, height, k);
    // Make a few candidates strongly (anti-)correlated with the query, so the test covers
    // the whole range of scores, not only values near 0.
    let n = query.len();
    for (i, v) in query.iter().enumerate() {
        batch[i] = 0.9 * v + 0.05;
        batch[n + i] = 1.0 - v;
        batch[2 * n + i] = 0.5 * v + 0.5 * batch[2 * n + i];
    }
    let mut gpu = vec![f32::NAN; k as usize];
    let mut cpu = vec![0.0; k as usize];
    let timing = ncc.score(&query, &batch, &mut gpu).unwrap();
    ncc_cpu(&query, &batch, &mut cpu);
    for (i, (g, c)) in gpu.iter().zip(&cpu).enumerate() {
        assert!((g - c).abs() <= 1e-4, "candidate {i}: GPU {g} vs CPU {c}");
    }
    assert!((cpu[0] - 1.0).abs() < 1e-6 && (cpu[1] + 1.0).abs() < 1e-6);
    let spread =
        cpu.iter().cloned().fold(f32::MIN, f32::max) - cpu.iter().cloned().fold(f32::MAX, f32::min);
    assert!(
        spread > 1.5,
        "scores should span most of [-1, 1], spread {spread}"
    );
    if t.gpu.info().timestamps {
        let timing = timing.expect("a timed dispatch");
        assert_eq!(timing.label, "ncc");
        assert!(timing.nanoseconds > 0.0);
    }
    drop(ncc);
    t.finish();
}

#[test]
fn gpu_ncc_equals_cpu_for_64_candidates_of_128x128() {
    compare(128, 128, 64, 10);
}

#[test]
fn gpu_ncc_equals_cpu_for_odd_size_176x47() {
    compare(176, 47, 64, 20);
}

#[test]
fn partial_batches_score_only_their_candidates() {
    let t = test_gpu(small_arena());
    let mut ncc = GpuNcc::new(&t.gpu, &t.arena, 33, 17, 16).unwrap();
    let query = structured_images(5, 33, 17, 1);
    let batch = structured_images(6, 33, 17, 5);
    let mut gpu = vec![0.0; 5];
    let mut cpu = vec![0.0; 5];
    ncc.score(&query, &batch, &mut gpu).unwrap();
    ncc_cpu(&query, &batch, &mut cpu);
    for (g, c) in gpu.iter().zip(&cpu) {
        assert!((g - c).abs() <= 1e-4, "GPU {g} vs CPU {c}");
    }
    drop(ncc);
    t.finish();
}

#[test]
fn constant_images_score_zero_not_nan() {
    let t = test_gpu(small_arena());
    let (w, h) = (128, 128);
    let n = (w * h) as usize;
    let mut ncc = GpuNcc::new(&t.gpu, &t.arena, w, h, 4).unwrap();
    let textured = structured_images(3, w, h, 1);
    let flat = vec![0.37f32; n];
    let mut batch = flat.clone();
    batch.extend_from_slice(&textured);
    batch.extend(std::iter::repeat_n(0.0f32, n));
    batch.extend(std::iter::repeat_n(1.0f32, n));

    let mut scores = vec![f32::NAN; 4];
    ncc.score(&textured, &batch, &mut scores).unwrap();
    assert_eq!(scores[0], 0.0, "flat candidate");
    assert!(
        (scores[1] - 1.0).abs() < 1e-4,
        "identical candidate scores {}",
        scores[1]
    );
    assert_eq!(scores[2], 0.0, "black candidate");
    assert_eq!(scores[3], 0.0, "white candidate");

    ncc.score(&flat, &batch, &mut scores).unwrap();
    assert!(scores.iter().all(|&s| s == 0.0), "flat query: {scores:?}");
    let mut cpu = vec![f32::NAN; 4];
    ncc_cpu(&flat, &batch, &mut cpu);
    assert!(
        cpu.iter().all(|&s| s == 0.0),
        "CPU reference on a flat query: {cpu:?}"
    );
    drop(ncc);
    t.finish();
}

#[test]
fn wrong_sizes_are_errors_not_panics() {
    let t = test_gpu(small_arena());
    let mut ncc = GpuNcc::new(&t.gpu, &t.arena, 16, 16, 4).unwrap();
    let query = vec![0.5f32; 256];
    let mut scores = vec![0.0; 5];
    let too_many = vec![0.5f32; 256 * 5];
    let err = ncc
        .score(&query, &too_many, &mut scores)
        .unwrap_err()
        .to_string();
    assert!(err.contains("capacity of 4"), "{err}");
    let err = ncc
        .score(&query[..100], &too_many[..256], &mut scores[..1])
        .unwrap_err()
        .to_string();
    assert!(err.contains("100 pixels"), "{err}");
    let err = ncc
        .score(&query, &too_many[..300], &mut scores[..1])
        .unwrap_err()
        .to_string();
    assert!(err.contains("whole number"), "{err}");
    drop(ncc);
    t.finish();
}

/// A candidate that is the query moved sideways scores 1 at exactly that shift, and the
/// GPU's crops score as the reference does for every candidate.
#[test]
fn the_shifted_score_finds_the_shift_and_equals_the_reference() {
    let (w, h, max_shift) = (60u32, 20u32, 4u32);
    let margin = 3usize;
    let wide_w = w as usize + 2 * margin;
    let wide = structured_images(31, wide_w as u32, h, 1);
    // The candidate whose shift is `s` shows the wide image from column `margin + s`.
    let view = |s: i32| -> Vec<f32> {
        let start = (margin as i32 + s) as usize;
        wide.chunks_exact(wide_w)
            .flat_map(|row| row[start..start + w as usize].iter().copied())
            .collect()
    };
    let query = view(0);
    let shifts = [-3, -1, 0, 2, 3];
    let mut batch: Vec<f32> = shifts.iter().flat_map(|&s| view(s)).collect();
    batch.extend(structured_images(32, w, h, 3));
    let t = test_gpu(small_arena());
    let mut ncc = ShiftedNcc::new(&t.gpu, &t.arena, w, h, max_shift, 8).unwrap();
    let mut gpu = Vec::new();
    ncc.score(&query, &batch, &mut gpu).unwrap();
    assert_eq!(gpu.len(), 8);
    let n = (w * h) as usize;
    for (i, (g, image)) in gpu.iter().zip(batch.chunks_exact(n)).enumerate() {
        let cpu = ncc_shifted(&query, image, w as usize, max_shift as usize);
        assert!(
            (g.0 - cpu.0).abs() <= 1e-4,
            "candidate {i}: GPU {g:?} vs CPU {cpu:?}"
        );
        if let Some(&s) = shifts.get(i) {
            assert_eq!(cpu.1, s, "candidate {i} was moved {s} pixels");
            assert_eq!(g.1, s, "candidate {i} on the GPU");
            assert!(cpu.0 > 0.9999, "candidate {i}: {}", cpu.0);
        } else {
            assert!(cpu.0 < 0.9, "an unrelated image scored {}", cpu.0);
        }
    }
    assert!(ShiftedNcc::new(&t.gpu, &t.arena, 8, h, 4, 1).is_err());
    drop(ncc);
    t.finish();
}
