//! Image frames as clients send them (JPEG, PNG, raw RGB8) to RGB8 pixels,
//! with the size checked against the session's frame before any decoding
//! work that size could blow up.

use super::preprocess::RgbFrame;
use crate::{Error, Result};
use std::io::Cursor;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageFormat {
    Jpeg,
    Png,
    Rgb8,
}

impl ImageFormat {
    pub fn name(self) -> &'static str {
        match self {
            ImageFormat::Jpeg => "JPEG",
            ImageFormat::Png => "PNG",
            ImageFormat::Rgb8 => "RGB8",
        }
    }
}

/// An image as received; `width`/`height` are required for RGB8 only
/// (encoded images carry their own).
#[derive(Debug, Clone, PartialEq)]
pub struct ImageInput {
    pub format: ImageFormat,
    pub data: Vec<u8>,
    pub width: Option<u32>,
    pub height: Option<u32>,
}

fn size_mismatch(what: &str, got: (u32, u32), expected: (u32, u32)) -> Error {
    Error::invalid(
        "frame.image",
        format!(
            "{what} is {}x{} but the session's frame is {}x{} (open the session with the camera's geometry)",
            got.0, got.1, expected.0, expected.1
        ),
    )
}

/// JPEG's end-of-image marker, allowing the zero padding some encoders add.
fn ends_with_eoi(data: &[u8]) -> bool {
    let end = data.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
    end >= 2 && data[end - 2..end] == [0xFF, 0xD9]
}

/// Decodes `input`, which must be `expected = (W, H)` pixels.
pub fn decode_image(input: &ImageInput, expected: (u32, u32)) -> Result<RgbFrame> {
    if input.data.is_empty() {
        return Err(Error::invalid("frame.image.data", "the image is empty"));
    }
    let (w, h) = expected;
    match input.format {
        ImageFormat::Rgb8 => {
            let (Some(iw), Some(ih)) = (input.width, input.height) else {
                return Err(Error::invalid("frame.image.width", "RGB8 images need width and height"));
            };
            if (iw, ih) != expected {
                return Err(size_mismatch("the RGB8 image", (iw, ih), expected));
            }
            RgbFrame::new(w as usize, h as usize, input.data.clone())
        }
        ImageFormat::Jpeg | ImageFormat::Png => {
            let format = match input.format {
                ImageFormat::Jpeg => image::ImageFormat::Jpeg,
                _ => image::ImageFormat::Png,
            };
            let name = input.format.name();
            // The decoder fills a truncated JPEG with grey and reports
            // success; a frame cut off in transit must be refused instead.
            if input.format == ImageFormat::Jpeg && !ends_with_eoi(&input.data) {
                return Err(Error::invalid(
                    "frame.image.data",
                    "cannot decode JPEG: the data is truncated (no end-of-image marker)",
                ));
            }
            let undecodable =
                |e: image::ImageError| Error::invalid("frame.image.data", format!("cannot decode {name}: {e}"));
            let reader = || image::ImageReader::with_format(Cursor::new(&input.data[..]), format);
            // The header's size first: a corrupt or hostile header must not
            // make us allocate for an image we would refuse anyway.
            let (iw, ih) = reader().into_dimensions().map_err(undecodable)?;
            if (iw, ih) != expected {
                return Err(size_mismatch(&format!("the {name} image"), (iw, ih), expected));
            }
            let mut limits = image::Limits::default();
            limits.max_image_width = Some(w);
            limits.max_image_height = Some(h);
            let mut reader = reader();
            reader.limits(limits);
            let decoded = reader.decode().map_err(undecodable)?.into_rgb8();
            RgbFrame::new(w as usize, h as usize, decoded.into_raw())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png(w: u32, h: u32) -> Vec<u8> {
        let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 9]));
        let mut out = Vec::new();
        img.write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png).unwrap();
        out
    }

    fn input(format: ImageFormat, data: Vec<u8>) -> ImageInput {
        ImageInput { format, data, width: None, height: None }
    }

    #[test]
    fn png_round_trips() {
        let f = decode_image(&input(ImageFormat::Png, png(5, 3)), (5, 3)).unwrap();
        assert_eq!((f.width, f.height), (5, 3));
        assert_eq!(&f.pixels[(2 * 5 + 4) * 3..(2 * 5 + 4) * 3 + 3], &[4, 2, 9]);
    }

    #[test]
    fn wrong_size_names_both_sizes() {
        let e = decode_image(&input(ImageFormat::Png, png(5, 3)), (8, 3)).unwrap_err().to_string();
        assert!(e.contains("frame.image") && e.contains("5x3") && e.contains("8x3"), "{e}");
    }

    #[test]
    fn corrupt_jpeg_is_invalid_input() {
        let mut data = vec![0xFF, 0xD8, 0xFF, 0xE0];
        data.extend([0u8; 40]);
        let e = decode_image(&input(ImageFormat::Jpeg, data), (8, 8)).unwrap_err();
        assert!(matches!(e, Error::InvalidInput { .. }));
        assert!(e.to_string().contains("cannot decode JPEG"), "{e}");
    }

    #[test]
    fn truncated_jpeg_is_refused() {
        let img = image::RgbImage::from_pixel(16, 16, image::Rgb([200, 10, 10]));
        let mut data = Vec::new();
        img.write_to(&mut Cursor::new(&mut data), image::ImageFormat::Jpeg).unwrap();
        assert!(decode_image(&input(ImageFormat::Jpeg, data.clone()), (16, 16)).is_ok());
        data.truncate(data.len() - 10);
        let e = decode_image(&input(ImageFormat::Jpeg, data), (16, 16)).unwrap_err().to_string();
        assert!(e.contains("truncated"), "{e}");
    }

    #[test]
    fn raw_needs_its_size() {
        let e = decode_image(&input(ImageFormat::Rgb8, vec![0; 12]), (2, 2)).unwrap_err().to_string();
        assert!(e.contains("frame.image.width"), "{e}");
        let raw = ImageInput { format: ImageFormat::Rgb8, data: vec![0; 12], width: Some(2), height: Some(2) };
        assert_eq!(decode_image(&raw, (2, 2)).unwrap().pixels.len(), 12);
        let e = decode_image(&raw, (4, 1)).unwrap_err().to_string();
        assert!(e.contains("2x2") && e.contains("4x1"), "{e}");
    }
}
