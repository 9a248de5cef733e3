//! Finding and loading the ONNX Runtime shared library (`ort` with
//! `load-dynamic`), and the execution providers.

use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

/// The library `tools/setup_ort.sh` unpacks, relative to the project root.
pub const SETUP_LIBRARY: &str = ".ort/cpu/libonnxruntime.so.1.31.1";
pub const SETUP_GPU_LIBRARY: &str = ".ort/gpu/libonnxruntime.so.1.31.1";

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Provider {
    Cpu,
    Cuda,
    Tensorrt,
}

impl std::str::FromStr for Provider {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s {
            "cpu" => Ok(Provider::Cpu),
            "cuda" => Ok(Provider::Cuda),
            "tensorrt" => Ok(Provider::Tensorrt),
            other => Err(Error::invalid("provider", format!("{other:?} is not one of cpu, cuda, tensorrt"))),
        }
    }
}

impl Provider {
    /// `detector.max_batch` when the configuration leaves it at 0. On CPU
    /// a batch costs its frames' compute in sequence, so waiting for a
    /// fuller one only adds `max_queue_delay_us` to a lone frame
    /// (docs/benchmarks.md, detector); a GPU runs a batch of 8 in about the
    /// time of one.
    pub fn default_max_batch(self) -> usize {
        match self {
            Provider::Cpu => 1,
            Provider::Cuda | Provider::Tensorrt => 8,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Provider::Cpu => "cpu",
            Provider::Cuda => "cuda",
            Provider::Tensorrt => "tensorrt",
        }
    }
}

/// The loaded runtime: ort's library handle is process-global, so is this.
#[derive(Debug, Clone)]
pub struct Runtime {
    pub path: PathBuf,
    pub environment: ort::environment::Environment,
}

static RUNTIME: OnceLock<Runtime> = OnceLock::new();
static LOADING: Mutex<()> = Mutex::new(());

/// Where to look, first hit wins: the configured path, `ORT_DYLIB_PATH`,
/// then what the setup step unpacks, under the working directory or any
/// ancestor of the executable (so `target/release/cylindtrack` finds the
/// project's `.ort/`).
pub fn candidate_paths(configured: Option<&Path>, provider: Provider) -> Vec<PathBuf> {
    if let Some(p) = configured {
        return vec![p.to_path_buf()];
    }
    if let Ok(p) = std::env::var("ORT_DYLIB_PATH")
        && !p.is_empty()
    {
        return vec![PathBuf::from(p)];
    }
    let relative = match provider {
        Provider::Cpu => [SETUP_LIBRARY, SETUP_GPU_LIBRARY],
        Provider::Cuda | Provider::Tensorrt => [SETUP_GPU_LIBRARY, SETUP_LIBRARY],
    };
    let mut roots: Vec<PathBuf> = std::env::current_dir().into_iter().collect();
    if let Ok(exe) = std::env::current_exe() {
        roots.extend(exe.ancestors().skip(1).map(Path::to_path_buf));
    }
    roots.iter().flat_map(|root| relative.iter().map(move |r| root.join(r))).collect()
}

/// Loads the runtime once per process. The file is checked before ort sees
/// it: ort panics (or, in some versions, waits) on a library it cannot open,
/// and a user needs one line saying which file and why.
pub fn load(configured: Option<&Path>, provider: Provider) -> Result<Runtime> {
    let _guard = LOADING.lock().unwrap_or_else(|p| p.into_inner());
    let candidates = candidate_paths(configured, provider);
    let path = candidates.iter().find(|p| p.is_file()).cloned().ok_or_else(|| {
        let tried: Vec<String> = candidates.iter().take(3).map(|p| p.display().to_string()).collect();
        Error::Unavailable(format!(
            "the ONNX Runtime library was not found (tried {}{}); run `bash tools/setup_ort.sh` or set detector.runtime / ORT_DYLIB_PATH",
            tried.join(", "),
            if candidates.len() > 3 { ", ..." } else { "" }
        ))
    })?;
    let path = path.canonicalize().map_err(|e| Error::io(&path, e))?;
    if let Some(loaded) = RUNTIME.get() {
        if loaded.path != path {
            return Err(Error::Config(format!(
                "ONNX Runtime is already loaded from {}; one process holds one runtime, {} cannot be loaded too",
                loaded.path.display(),
                path.display()
            )));
        }
        return Ok(loaded.clone());
    }
    let environment = ort::init_from(&path)
        .map_err(|e| Error::Unavailable(format!("cannot load ONNX Runtime from {}: {e}", path.display())))?
        .with_name("cylindtrack")
        .build()
        .map_err(|e| Error::Unavailable(format!("ONNX Runtime from {} failed to start: {e}", path.display())))?;
    let runtime = Runtime { path, environment };
    let _ = RUNTIME.set(runtime.clone());
    Ok(runtime)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_library_is_one_clear_line() {
        let e = load(Some(Path::new("/nonexistent/libonnxruntime.so")), Provider::Cpu).unwrap_err().to_string();
        assert!(e.contains("/nonexistent/libonnxruntime.so") && e.contains("setup_ort.sh"), "{e}");
        assert!(!e.contains('\n'));
    }

    #[test]
    fn a_file_that_is_not_the_runtime_is_refused_without_panicking() {
        let dir = tempfile::tempdir().unwrap();
        let fake = dir.path().join("libonnxruntime.so");
        std::fs::write(&fake, b"not an ELF file").unwrap();
        // Another test of this binary may already hold the real runtime, in
        // which case the refusal names that instead; either way no panic.
        let e = load(Some(&fake), Provider::Cpu).unwrap_err().to_string();
        assert!(e.contains("libonnxruntime.so"), "{e}");
    }
}
