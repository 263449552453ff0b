//! Images as the datasets store them: 8-bit RGB, 8-bit label ids, 16-bit depth in mm.

use std::path::Path;

use super::{DataError, DataResult};

/// Luma (Rec. 601) of linear RGB, in the units of its input: the grey that NCC, the search
/// and the feature models see, for camera images and renders alike.
pub fn luma([r, g, b]: [f32; 3]) -> f32 {
    0.299 * r + 0.587 * g + 0.114 * b
}

/// 8-bit RGB, row-major, origin top-left.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

/// One 8-bit value per pixel (KITTI-360 semantic label ids, grayscale).
#[derive(Debug, Clone, PartialEq)]
pub struct GrayImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

/// Depth along the optical axis in metres; 0 where there is none.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<f32>,
}

impl RgbImage {
    pub fn new(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            data: vec![0; (width * height * 3) as usize],
        }
    }

    /// Luma (Rec. 601) in [0, 1], the input of NCC and of the feature models.
    pub fn to_gray_f32(&self) -> Vec<f32> {
        self.data
            .chunks_exact(3)
            .map(|p| luma([p[0], p[1], p[2]].map(f32::from)) / 255.0)
            .collect()
    }

    /// The same luma as 8-bit (the input of the OpenCV features).
    pub fn to_gray(&self) -> GrayImage {
        GrayImage {
            width: self.width,
            height: self.height,
            data: self
                .to_gray_f32()
                .iter()
                .map(|v| (v * 255.0 + 0.5).clamp(0.0, 255.0) as u8)
                .collect(),
        }
    }
}

impl GrayImage {
    pub fn new(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            data: vec![0; (width * height) as usize],
        }
    }

    pub fn get(&self, x: u32, y: u32) -> u8 {
        self.data[(y * self.width + x) as usize]
    }
}

fn open(path: &Path) -> DataResult<image::DynamicImage> {
    if !path.is_file() {
        return Err(DataError::io(path, "no such file"));
    }
    image::open(path).map_err(|e| DataError::format(path, format!("cannot decode the image: {e}")))
}

fn check_size(path: &Path, got: (u32, u32), want: Option<(u32, u32)>) -> DataResult<()> {
    match want {
        Some(w) if w != got => Err(DataError::format(
            path,
            format!("image is {}x{}, expected {}x{}", got.0, got.1, w.0, w.1),
        )),
        _ => Ok(()),
    }
}

/// Reads a PNG or JPEG as RGB; `expect` checks its size.
pub fn read_rgb(path: &Path, expect: Option<(u32, u32)>) -> DataResult<RgbImage> {
    let img = open(path)?.into_rgb8();
    check_size(path, img.dimensions(), expect)?;
    Ok(RgbImage {
        width: img.width(),
        height: img.height(),
        data: img.into_raw(),
    })
}

/// Refuses an image whose pixel type is not `want`, naming the file.
fn expect_type(
    path: &Path,
    img: &image::DynamicImage,
    want: image::ColorType,
    what: &str,
) -> DataResult<()> {
    if img.color() != want {
        return Err(DataError::format(
            path,
            format!("expected {what}, found {:?}", img.color()),
        ));
    }
    Ok(())
}

/// Reads an 8-bit single-channel PNG (label ids must not be converted from colour).
pub fn read_gray(path: &Path, expect: Option<(u32, u32)>) -> DataResult<GrayImage> {
    let img = open(path)?;
    expect_type(
        path,
        &img,
        image::ColorType::L8,
        "an 8-bit single-channel image",
    )?;
    let img = img.into_luma8();
    check_size(path, img.dimensions(), expect)?;
    Ok(GrayImage {
        width: img.width(),
        height: img.height(),
        data: img.into_raw(),
    })
}

/// Reads a 16-bit depth PNG in millimetres; `invalid` values (and 0) become 0.
pub fn read_depth_mm(
    path: &Path,
    expect: Option<(u32, u32)>,
    invalid: u16,
) -> DataResult<DepthImage> {
    let img = open(path)?;
    expect_type(
        path,
        &img,
        image::ColorType::L16,
        "a 16-bit single-channel depth image",
    )?;
    let img = img.into_luma16();
    check_size(path, img.dimensions(), expect)?;
    let data = img
        .as_raw()
        .iter()
        .map(|&d| {
            if d == 0 || d == invalid {
                0.0
            } else {
                d as f32 / 1000.0
            }
        })
        .collect();
    Ok(DepthImage {
        width: img.width(),
        height: img.height(),
        data,
    })
}

fn save(path: &Path, result: image::ImageResult<()>) -> DataResult<()> {
    result.map_err(|e| DataError::io(path, format!("cannot write the image: {e}")))
}

pub fn write_rgb_png(path: &Path, img: &RgbImage) -> DataResult<()> {
    save(
        path,
        image::save_buffer(
            path,
            &img.data,
            img.width,
            img.height,
            image::ExtendedColorType::Rgb8,
        ),
    )
}

pub fn write_gray_png(path: &Path, img: &GrayImage) -> DataResult<()> {
    save(
        path,
        image::save_buffer(
            path,
            &img.data,
            img.width,
            img.height,
            image::ExtendedColorType::L8,
        ),
    )
}
