//! Bytes as a PNG, a JPEG and a raw RGB8 frame for a 64x32 session: refused
//! with a reason or decoded to exactly that size, never allocating for a
//! size a header only claims (libFuzzer's memory limit catches that).
#![no_main]

use cylindtrack::detector::{ImageFormat, ImageInput, decode_image};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    for (format, width, height) in
        [(ImageFormat::Png, None, None), (ImageFormat::Jpeg, None, None), (ImageFormat::Rgb8, Some(64), Some(32))]
    {
        let input = ImageInput { format, data: data.to_vec(), width, height };
        match decode_image(&input, (64, 32)) {
            Ok(frame) => assert_eq!((frame.width, frame.height, frame.pixels.len()), (64, 32, 64 * 32 * 3)),
            Err(e) => cylindtrack_fuzz::check_error(&e.into()),
        }
    }
});
