//! The PoseNet adapter: the only module that knows `ort` (ONNX Runtime).
//!
//! A model keeps contract `posenet-v1` (docs/model-contract.md): input `image` float32
//! `[N,3,H,W]`, RGB normalised by the model's mean/std; outputs `position` `[N,3]` (world
//! metres) and `orientation` `[N,4]` (`qw,qx,qy,qz`), together a `world_from_camera` pose with
//! OpenCV camera axes. [`inspect`] checks that contract, [`PoseNet`] runs a model, and
//! [`ModelCache`] keeps a few loaded models keyed by their sha256.
//!
//! ONNX Runtime is loaded at run time (`ort`'s `load-dynamic`) by [`init_runtime`], once per
//! process: ONNX Runtime allows one environment per process, ever.

mod cache;
mod contract;

use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};
use std::time::Instant;

use ort::environment::Environment;
use ort::session::Session;
use ort::value::TensorRef;

use crate::geometry::{Point3, UnitQuaternion, WorldFromCamera};

pub use cache::ModelCache;
pub use contract::{
    CONTRACT, DEFAULT_INPUT_SIZE, IMAGENET_MEAN, IMAGENET_STD, INPUT, KEY_CONTRACT,
    KEY_DATASET_SHA256, KEY_INPUT_HEIGHT, KEY_INPUT_SIZE, KEY_INPUT_WIDTH, KEY_MEAN, KEY_PRESET,
    KEY_STD, MAX_SIDE, MIN_SIDE, ModelInfo, ORIENTATION, POSITION,
};

/// Where `scripts/setup.sh` puts the library, relative to the crate root (or the current
/// directory of a deployed service).
pub const DEFAULT_DYLIB: &str = ".ort/lib/libonnxruntime.so";

/// An error of the runtime or of running a model (not of the model's contract).
#[derive(Debug, thiserror::Error)]
pub enum PosenetError {
    /// The ONNX Runtime library could not be loaded from `path`.
    #[error("cannot load the ONNX Runtime library {}: {reason}", path.display())]
    RuntimeLoad { path: PathBuf, reason: String },
    /// The ONNX Runtime environment could not be created.
    #[error("cannot create the ONNX Runtime environment: {0}")]
    Environment(String),
    /// The input buffer does not fit the model.
    #[error("invalid input: {0}")]
    Input(String),
    /// ONNX Runtime failed while running the model.
    #[error("ONNX Runtime failed to run the model: {0}")]
    Run(String),
    /// The model answered something the contract does not allow (wrong shape, NaN, a zero
    /// quaternion).
    #[error("the model's output is unusable: {0}")]
    Output(String),
}

impl PosenetError {
    /// A stable snake_case code.
    pub fn code(&self) -> &'static str {
        match self {
            PosenetError::RuntimeLoad { .. } => "onnx_runtime_missing",
            PosenetError::Environment(_) => "onnx_runtime_failed",
            PosenetError::Input(_) => "invalid_input",
            PosenetError::Run(_) => "inference_failed",
            PosenetError::Output(_) => "invalid_model_output",
        }
    }
}

/// Why a model was refused (or could not be checked).
#[derive(Debug, thiserror::Error)]
pub enum ContractError {
    /// The bytes are not an ONNX model at all.
    #[error("the file is not an ONNX model: {0}")]
    NotOnnx(String),
    /// An ONNX model that breaks contract `posenet-v1`; the message says what is wrong.
    #[error("the model breaks contract posenet-v1: {0}")]
    ContractViolation(String),
    /// ONNX Runtime itself is not available (a server fault, not the model's).
    #[error(transparent)]
    Runtime(#[from] PosenetError),
}

impl ContractError {
    /// A stable snake_case code: `not_onnx`, `contract_violation`, or the runtime's code.
    pub fn code(&self) -> &'static str {
        match self {
            ContractError::NotOnnx(_) => "not_onnx",
            ContractError::ContractViolation(_) => "contract_violation",
            ContractError::Runtime(e) => e.code(),
        }
    }

    /// Whether the model is at fault (a 4xx), not the service.
    pub fn is_model_fault(&self) -> bool {
        !matches!(self, ContractError::Runtime(_))
    }
}

/// Raw output rows of a batch: `position` (`x,y,z`) and `orientation` (`qw,qx,qy,qz`), one per
/// image.
pub type OutputRows = (Vec<[f32; 3]>, Vec<[f32; 4]>);

/// How long one [`PoseNet::predict`] took, milliseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Timing {
    /// Resizing and normalising the image.
    pub preprocess_ms: f64,
    /// ONNX Runtime's run (waiting for the session included).
    pub inference_ms: f64,
}

static ENVIRONMENT: OnceLock<Environment> = OnceLock::new();
static INIT: Mutex<()> = Mutex::new(());

/// The library to load: `dylib` if given, else `ORT_DYLIB_PATH`, else [`DEFAULT_DYLIB`] relative
/// to the current directory, else the same path under the crate root (for tests and
/// `cargo run`). An explicit choice (argument or variable) is never replaced by a fallback.
fn dylib_candidates(dylib: Option<&Path>) -> Vec<PathBuf> {
    if let Some(path) = dylib {
        return vec![path.to_path_buf()];
    }
    if let Some(path) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        return vec![PathBuf::from(path)];
    }
    vec![
        PathBuf::from(DEFAULT_DYLIB),
        Path::new(env!("CARGO_MANIFEST_DIR")).join(DEFAULT_DYLIB),
    ]
}

/// Loads ONNX Runtime and creates the process's one environment. Call it once at start-up; later
/// calls return `Ok` at once (the library and environment stay for the life of the process, so a
/// different `dylib` later is ignored). A missing or unloadable library is
/// [`PosenetError::RuntimeLoad`] naming the path tried and the loader's reason; never a panic.
pub fn init_runtime(dylib: Option<&Path>) -> Result<(), PosenetError> {
    environment(dylib).map(|_| ())
}

fn environment(dylib: Option<&Path>) -> Result<&'static Environment, PosenetError> {
    if let Some(env) = ENVIRONMENT.get() {
        return Ok(env);
    }
    let _guard = INIT.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(env) = ENVIRONMENT.get() {
        return Ok(env);
    }
    let candidates = dylib_candidates(dylib);
    let path = candidates
        .iter()
        .find(|p| p.exists())
        .cloned()
        .ok_or_else(|| PosenetError::RuntimeLoad {
            path: candidates[0].clone(),
            reason: format!(
                "no such file (tried {}); run scripts/setup.sh, or set --ort-dylib-path / \
                 ORT_DYLIB_PATH to libonnxruntime.so.1.NN (NN >= 24)",
                candidates
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        })?;
    // ort makes a relative path relative to the executable's directory when that exists; make
    // it absolute here so that it means the current directory, as the user meant.
    let path = std::path::absolute(&path).unwrap_or(path);
    let builder = ort::init_from(&path).map_err(|e| PosenetError::RuntimeLoad {
        path: path.clone(),
        reason: load_error_text(&e),
    })?;
    let env = builder
        .with_name("bimloc")
        .with_telemetry(false)
        .build()
        .map_err(|e| PosenetError::Environment(e.to_string()))?;
    tracing::info!(dylib = %path.display(), "ONNX Runtime loaded");
    Ok(ENVIRONMENT.get_or_init(|| env))
}

/// The loader's error with its causes (dlopen's reason is in `source()`).
fn load_error_text(err: &ort::LoadDynamicError) -> String {
    let mut text = match err {
        ort::LoadDynamicError::Dlopen { error, .. } => error.to_string(),
        other => other.to_string(),
    };
    let mut source: Option<&dyn std::error::Error> = match err {
        ort::LoadDynamicError::Dlopen { error, .. } => std::error::Error::source(error),
        other => std::error::Error::source(other),
    };
    while let Some(cause) = source {
        text.push_str(": ");
        text.push_str(&cause.to_string());
        source = cause.source();
    }
    text
}

/// Opens `onnx` in a session with `intra_threads` intra-op threads (spinning off).
fn open_session(onnx: &[u8], intra_threads: usize) -> Result<Session, ContractError> {
    let header = contract::sniff_onnx(onnx).map_err(ContractError::NotOnnx)?;
    let env = environment(None)?;
    let runtime = |e: &dyn std::fmt::Display| {
        ContractError::Runtime(PosenetError::Environment(format!(
            "configuring a session: {e}"
        )))
    };
    let mut builder = Session::builder(env)
        .map_err(|e| runtime(&e))?
        .with_intra_threads(intra_threads.max(1))
        .map_err(|e| runtime(&e))?
        .with_inter_threads(1)
        .map_err(|e| runtime(&e))?
        .with_intra_op_spinning(false)
        .map_err(|e| runtime(&e))?;
    builder.commit_from_memory(onnx).map_err(|e| {
        let ir = header
            .ir_version
            .map_or_else(String::new, |v| format!(" (IR version {v})"));
        match e.code() {
            ort::ErrorCode::InvalidProtobuf => {
                ContractError::NotOnnx(format!("ONNX Runtime cannot parse it{ir}: {}", e.message()))
            }
            _ => ContractError::ContractViolation(format!(
                "ONNX Runtime cannot load the model{ir}: {} (posenet-v1 models use opset 17, IR \
                 version 8)",
                without_source_location(e.message())
            )),
        }
    })
}

/// ONNX Runtime's message without the C++ location it may start with
/// (`/onnxruntime_src/...cc:256 onnxruntime::Model::Model(...) Unsupported model IR version`).
fn without_source_location(message: &str) -> &str {
    if !message.starts_with('/') {
        return message;
    }
    let Some(open) = message.find('(') else {
        return message;
    };
    let mut depth = 0usize;
    for (i, c) in message[open..].char_indices() {
        match c {
            '(' => depth += 1,
            ')' => {
                depth -= 1;
                if depth == 0 {
                    return message[open + i + 1..].trim_start();
                }
            }
            _ => {}
        }
    }
    message
}

/// Loads `onnx` and checks contract `posenet-v1`: what the model says about itself, or why it
/// is refused ([`ContractError::NotOnnx`], [`ContractError::ContractViolation`]).
pub fn inspect(onnx: &[u8]) -> Result<ModelInfo, ContractError> {
    let session = open_session(onnx, 1)?;
    contract::check(&session)
}

/// A loaded PoseNet model: one ONNX Runtime session behind a mutex (a session runs with
/// `&mut`), so `predict` takes `&self` and a `PoseNet` can be shared between threads. Calls
/// from several threads take turns; the service bounds concurrency with its CPU limiter.
pub struct PoseNet {
    info: ModelInfo,
    session: Mutex<Session>,
}

impl std::fmt::Debug for PoseNet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PoseNet").field("info", &self.info).finish()
    }
}

impl PoseNet {
    /// Loads and checks `onnx` (see [`inspect`]) with `intra_threads` intra-op threads.
    pub fn load(onnx: &[u8], intra_threads: usize) -> Result<PoseNet, ContractError> {
        let session = open_session(onnx, intra_threads)?;
        let info = contract::check(&session)?;
        Ok(PoseNet {
            info,
            session: Mutex::new(session),
        })
    }

    /// What the model says about itself.
    pub fn info(&self) -> &ModelInfo {
        &self.info
    }

    /// The coarse pose of `rgb`: resized (bilinear) to the model's input, normalised with its
    /// mean/std, run, and the quaternion unit-normalised.
    pub fn predict(
        &self,
        rgb: &image::RgbImage,
    ) -> Result<(WorldFromCamera, Timing), PosenetError> {
        let start = Instant::now();
        let tensor = self.preprocess(rgb)?;
        let preprocessed = Instant::now();
        let (positions, orientations) = self.run_tensor(&tensor, 1)?;
        let done = Instant::now();
        let pose = to_pose(positions[0], orientations[0])?;
        Ok((
            pose,
            Timing {
                preprocess_ms: (preprocessed - start).as_secs_f64() * 1e3,
                inference_ms: (done - preprocessed).as_secs_f64() * 1e3,
            },
        ))
    }

    /// `rgb` as the model's `[1,3,H,W]` input: bilinear resize, then `(v / 255 - mean) / std`.
    pub fn preprocess(&self, rgb: &image::RgbImage) -> Result<Vec<f32>, PosenetError> {
        if rgb.width() == 0 || rgb.height() == 0 {
            return Err(PosenetError::Input("the image is empty".into()));
        }
        let (w, h) = (self.info.input_width, self.info.input_height);
        let resized;
        let img = if rgb.dimensions() == (w, h) {
            rgb
        } else {
            resized = image::imageops::resize(rgb, w, h, image::imageops::FilterType::Triangle);
            &resized
        };
        let plane = (w * h) as usize;
        let mut chw = vec![0f32; 3 * plane];
        let scale: [f32; 3] = std::array::from_fn(|c| 1.0 / (255.0 * self.info.std[c]));
        let offset: [f32; 3] = std::array::from_fn(|c| self.info.mean[c] / self.info.std[c]);
        for (i, px) in img.pixels().enumerate() {
            for c in 0..3 {
                chw[c * plane + i] = f32::from(px.0[c]) * scale[c] - offset[c];
            }
        }
        Ok(chw)
    }

    /// Runs the model on an already-normalised `[n,3,H,W]` buffer; the raw `position` and
    /// `orientation` rows (the quaternions are not normalised here).
    pub fn run_tensor(&self, chw: &[f32], n: usize) -> Result<OutputRows, PosenetError> {
        let (w, h) = (
            self.info.input_width as usize,
            self.info.input_height as usize,
        );
        if n == 0 {
            return Err(PosenetError::Input("the batch is empty".into()));
        }
        if let Some(fixed) = self.info.fixed_batch
            && n != fixed as usize
        {
            return Err(PosenetError::Input(format!(
                "the model takes batches of exactly {fixed}, not {n}"
            )));
        }
        let want = n * 3 * h * w;
        if chw.len() != want {
            return Err(PosenetError::Input(format!(
                "a [{n},3,{h},{w}] input has {want} values, but the buffer has {}",
                chw.len()
            )));
        }
        let input = TensorRef::from_array_view(([n, 3, h, w], chw))
            .map_err(|e| PosenetError::Input(e.to_string()))?;
        let mut session = self.session.lock().unwrap_or_else(|e| e.into_inner());
        let outputs = session
            .run(ort::inputs![INPUT => input])
            .map_err(|e| PosenetError::Run(e.to_string()))?;
        let rows = |name: &str, width: usize| -> Result<Vec<f32>, PosenetError> {
            let value = outputs
                .get(name)
                .ok_or_else(|| PosenetError::Output(format!("no output {name:?}")))?;
            let (shape, data) = value
                .try_extract_tensor::<f32>()
                .map_err(|e| PosenetError::Output(format!("output {name:?}: {e}")))?;
            if shape[..] != [n as i64, width as i64] {
                return Err(PosenetError::Output(format!(
                    "output {name:?} has shape {shape}, expected [{n}, {width}]"
                )));
            }
            Ok(data.to_vec())
        };
        let position = rows(POSITION, 3)?;
        let orientation = rows(ORIENTATION, 4)?;
        Ok((
            position
                .chunks_exact(3)
                .map(|r| [r[0], r[1], r[2]])
                .collect(),
            orientation
                .chunks_exact(4)
                .map(|r| [r[0], r[1], r[2], r[3]])
                .collect(),
        ))
    }
}

/// One output row as a pose: `position` in world metres, `orientation` `qw,qx,qy,qz`
/// unit-normalised. Non-finite values or a zero quaternion are [`PosenetError::Output`].
pub fn to_pose(position: [f32; 3], orientation: [f32; 4]) -> Result<WorldFromCamera, PosenetError> {
    if position.iter().chain(&orientation).any(|v| !v.is_finite()) {
        return Err(PosenetError::Output(format!(
            "non-finite values: position {position:?}, orientation {orientation:?}"
        )));
    }
    let [qw, qx, qy, qz] = orientation.map(f64::from);
    let q = nalgebra::Quaternion::new(qw, qx, qy, qz);
    let norm = q.norm();
    if norm < 1e-6 {
        return Err(PosenetError::Output(format!(
            "the orientation quaternion {orientation:?} has (almost) zero length"
        )));
    }
    let [x, y, z] = position.map(f64::from);
    Ok(WorldFromCamera::new(
        Point3::new(x, y, z),
        UnitQuaternion::from_quaternion(q),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn poses_are_unit_normalised_and_checked() {
        let pose = to_pose([1.0, 2.0, 3.0], [2.0, 0.0, 0.0, 0.0]).unwrap();
        assert_eq!(pose.position(), Point3::new(1.0, 2.0, 3.0));
        assert!((pose.orientation().into_inner().norm() - 1.0).abs() < 1e-12);
        assert_eq!(
            to_pose([0.0; 3], [0.0; 4]).unwrap_err().code(),
            "invalid_model_output"
        );
        assert!(to_pose([f32::NAN, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]).is_err());
    }

    #[test]
    fn runtime_messages_lose_their_source_location() {
        let raw = "/onnxruntime_src/onnxruntime/core/graph/model.cc:256 \
                   onnxruntime::Model::Model(onnx::ModelProto&&, const onnxruntime::PathString&) \
                   Unsupported model IR version: 14, max supported IR version: 13";
        assert_eq!(
            without_source_location(raw),
            "Unsupported model IR version: 14, max supported IR version: 13"
        );
        assert_eq!(without_source_location("plain (text)"), "plain (text)");
    }

    #[test]
    fn not_onnx_is_refused_before_the_runtime() {
        let err = inspect(b"definitely not a model").unwrap_err();
        assert_eq!(err.code(), "not_onnx", "{err}");
    }
}
