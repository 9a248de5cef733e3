//! Text as a detector's model contract (the TOML beside the .onnx).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|text: &str| {
    match cylindtrack::detector::ModelSpec::from_toml(text, std::path::Path::new("fuzz.toml")) {
        Ok(spec) => {
            let _ = spec.output_names();
            assert!(spec.input_len() > 0);
        }
        Err(e) => cylindtrack_fuzz::check_error(&e.into()),
    }
});
