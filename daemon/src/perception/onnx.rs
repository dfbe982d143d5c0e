//! ONNX Runtime through `ort`, loaded at run time from a library file (`load-dynamic`): the
//! daemon links no ONNX Runtime, so one binary runs with whichever 1.31+ CPU build is installed
//! (models/fetch.py takes the PyPI wheel's), and a robot without perception needs none.
//!
//! One ort environment per process, made on first use and shared by every session; a second
//! request for another library path is an error, not a silent second load. The environment
//! owns one intra-op thread pool that the detector and the embedder share: two sessions with
//! pools of their own would have 4 threads fight for 2 cores (measured: OSNet x0_25 at batch 16
//! took 43 ms between YOLO runs with spinning per-session pools, 23.5 ms alone).

use ort::environment::Environment;
use ort::session::Session;
use ort::session::builder::GraphOptimizationLevel;
use ort::value::{TensorElementType, ValueType};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// What can go wrong before the first frame: each names the file and what to do.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("ONNX Runtime library {path}: {reason} (models/fetch.py provides one; or set perception.onnx_runtime)")]
    Runtime { path: PathBuf, reason: String },
    #[error("model {path}: {reason}")]
    Model { path: PathBuf, reason: String },
}

static ENV: OnceLock<Result<(PathBuf, Environment), String>> = OnceLock::new();

/// The process's ort environment, loading `library` on first use with `pool` as the shared
/// thread pool (the first caller's settings hold for the process).
pub fn environment(library: &Path, pool: PoolSettings) -> Result<Environment, ModelError> {
    let err = |reason: String| ModelError::Runtime { path: library.to_path_buf(), reason };
    let made = ENV.get_or_init(|| {
        if !library.is_file() {
            return Err("no such file".to_string());
        }
        // Resolved once so that a relative path names one file for the whole process.
        let path = library.canonicalize().map_err(|e| e.to_string())?;
        let builder = ort::init_from(&path).map_err(|e| format!("cannot load: {e}"))?;
        let threads = ort::environment::GlobalThreadPoolOptions::default()
            .with_intra_threads(pool.threads)
            .and_then(|o| o.with_inter_threads(1))
            .and_then(|o| o.with_spin_control(pool.spin))
            .map_err(|e| e.to_string())?;
        let env = builder
            .with_name("swarm-reid")
            .with_telemetry(false)
            .with_global_thread_pool(threads)
            .build()
            .map_err(|e| e.to_string())?;
        Ok((path, env))
    });
    match made {
        Ok((path, env)) => {
            let asked = library.canonicalize().unwrap_or_else(|_| library.to_path_buf());
            if &asked != path {
                return Err(err(format!("this process already loaded ONNX Runtime from {}", path.display())));
            }
            Ok(env.clone())
        }
        Err(reason) => Err(err(reason.clone())),
    }
}

/// The shared thread pool's settings.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PoolSettings {
    /// Intra-op threads (the whole machine has 2 cores).
    pub threads: usize,
    /// Let ONNX Runtime's workers spin between runs: lower latency, but they burn a core that
    /// zenoh and the owner loop share.
    pub spin: bool,
}

/// A session on `model`, on the environment's thread pool.
pub fn open(env: &Environment, model: &Path) -> Result<Session, ModelError> {
    let err = |reason: String| ModelError::Model { path: model.to_path_buf(), reason };
    if !model.is_file() {
        return Err(err(
            "no such file (`python3 models/fetch.py full` provides the default models, `minimal` the test set)".into(),
        ));
    }
    let e = |x: ort::Error<_>| err(x.to_string());
    let b = Session::builder(env).map_err(|x| err(x.to_string()))?;
    let mut builder = b.with_optimization_level(GraphOptimizationLevel::Level3).map_err(e)?;
    builder.commit_from_file(model).map_err(|e| err(format!("not a model ONNX Runtime can load: {e}")))
}

/// The one float tensor input or output of a model: its shape, `-1` for a dynamic dimension.
pub fn float_tensor(session: &Session, model: &Path, output: bool) -> Result<Vec<i64>, ModelError> {
    let (which, outlets) = if output { ("output", session.outputs()) } else { ("input", session.inputs()) };
    let err = |reason: String| ModelError::Model { path: model.to_path_buf(), reason };
    let [one] = outlets else {
        return Err(err(format!("expected one {which}, the model has {}", outlets.len())));
    };
    match one.dtype() {
        ValueType::Tensor { ty: TensorElementType::Float32, shape, .. } => Ok(shape.to_vec()),
        other => Err(err(format!("{which} `{}` is {other:?}, expected a float32 tensor", one.name()))),
    }
}

/// A metadata entry (Ultralytics writes `task`, `kpt_shape`, `names`, `imgsz`).
pub fn meta(session: &Session, key: &str) -> Option<String> {
    session.metadata().ok().and_then(|m| m.custom(key))
}
