//! Contract `posenet-v1` (docs/model-contract.md): what a model must look like, read from an
//! ONNX Runtime session's inputs, outputs and metadata properties.

use ort::session::Session;
use ort::value::{TensorElementType, ValueType};

use super::ContractError;

/// The one contract this build speaks.
pub const CONTRACT: &str = "posenet-v1";

/// Metadata property: the contract name (`posenet-v1`). Optional; another value is refused.
pub const KEY_CONTRACT: &str = "bimloc.contract";
/// Metadata property: the network input size, `WxH` (e.g. `224x224`).
pub const KEY_INPUT_SIZE: &str = "bimloc.input_size";
/// Metadata property: the input width, pixels (an alternative to `bimloc.input_size`).
pub const KEY_INPUT_WIDTH: &str = "bimloc.input_width";
/// Metadata property: the input height, pixels (an alternative to `bimloc.input_size`).
pub const KEY_INPUT_HEIGHT: &str = "bimloc.input_height";
/// Metadata property: per-channel RGB mean, JSON `[r, g, b]` on the 0..1 scale.
pub const KEY_MEAN: &str = "bimloc.mean";
/// Metadata property: per-channel RGB standard deviation, JSON `[r, g, b]` on the 0..1 scale.
pub const KEY_STD: &str = "bimloc.std";
/// Metadata property (informative): SHA-256 of the dataset the model was trained on.
pub const KEY_DATASET_SHA256: &str = "bimloc.dataset_sha256";
/// Metadata property (informative): the pipeline preset, e.g. `posenet-googlenet-224-b500`.
pub const KEY_PRESET: &str = "bimloc.preset";

/// The input size without metadata or a static input shape (PoseNet's 224x224).
pub const DEFAULT_INPUT_SIZE: u32 = 224;
/// The ImageNet mean, the default when `bimloc.mean` is absent.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// The ImageNet standard deviation, the default when `bimloc.std` is absent.
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];
/// Input sides outside `MIN_SIDE..=MAX_SIDE` pixels are refused.
pub const MIN_SIDE: u32 = 8;
/// See [`MIN_SIDE`].
pub const MAX_SIDE: u32 = 4096;

/// The input's name.
pub const INPUT: &str = "image";
/// The position output's name (`[N,3]`, world metres).
pub const POSITION: &str = "position";
/// The orientation output's name (`[N,4]`, `qw,qx,qy,qz`).
pub const ORIENTATION: &str = "orientation";

/// What a model that keeps the contract says about itself.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelInfo {
    /// `posenet-v1`.
    pub contract: String,
    /// Network input width, pixels.
    pub input_width: u32,
    /// Network input height, pixels.
    pub input_height: u32,
    /// Per-channel RGB mean (0..1 scale) the input is normalised with: `(rgb / 255 - mean) / std`.
    pub mean: [f32; 3],
    /// Per-channel RGB standard deviation (0..1 scale).
    pub std: [f32; 3],
    /// Every metadata property of the ONNX model, as strings.
    pub metadata: serde_json::Map<String, serde_json::Value>,
    /// The batch dimension of `image`: `None` when dynamic, else its fixed value (1).
    pub fixed_batch: Option<u32>,
}

fn violation(message: impl Into<String>) -> ContractError {
    ContractError::ContractViolation(message.into())
}

/// A tensor outlet's element type and shape (`-1` for a dynamic dimension), or a violation.
fn tensor_of<'a>(
    what: &str,
    dtype: &'a ValueType,
) -> Result<(TensorElementType, &'a [i64]), ContractError> {
    match dtype {
        ValueType::Tensor { ty, shape, .. } => Ok((*ty, &shape[..])),
        other => Err(violation(format!(
            "{what} must be a tensor, but it is {other}"
        ))),
    }
}

fn dims_text(shape: &[i64]) -> String {
    let dims: Vec<String> = shape
        .iter()
        .map(|d| if *d < 0 { "?".into() } else { d.to_string() })
        .collect();
    format!("[{}]", dims.join(","))
}

/// Checks the inputs, outputs and metadata of `session` against `posenet-v1`.
pub(crate) fn check(session: &Session) -> Result<ModelInfo, ContractError> {
    // --- metadata --------------------------------------------------------------------------
    let metadata_handle = session
        .metadata()
        .map_err(|e| violation(format!("the model's metadata cannot be read: {e}")))?;
    let mut metadata = serde_json::Map::new();
    let mut keys = metadata_handle
        .custom_keys()
        .map_err(|e| violation(format!("the model's metadata keys cannot be read: {e}")))?;
    keys.sort();
    for key in keys {
        let value = metadata_handle.custom(&key).unwrap_or_default();
        metadata.insert(key, serde_json::Value::String(value));
    }
    drop(metadata_handle);
    let prop = |key: &str| metadata.get(key).and_then(|v| v.as_str()).map(str::trim);

    if let Some(contract) = prop(KEY_CONTRACT)
        && contract != CONTRACT
    {
        return Err(violation(format!(
            "metadata {KEY_CONTRACT} is {contract:?}, but this service speaks {CONTRACT:?}"
        )));
    }

    // --- input -----------------------------------------------------------------------------
    let inputs = session.inputs();
    let names: Vec<&str> = inputs.iter().map(|o| o.name()).collect();
    let Some(image) = inputs.iter().find(|o| o.name() == INPUT) else {
        return Err(violation(format!(
            "the model must have an input named {INPUT:?}; its inputs are {names:?}"
        )));
    };
    if inputs.len() != 1 {
        return Err(violation(format!(
            "the model must have exactly one input ({INPUT:?}); its inputs are {names:?}"
        )));
    }
    let (ty, shape) = tensor_of(&format!("input {INPUT:?}"), image.dtype())?;
    if ty != TensorElementType::Float32 {
        return Err(violation(format!(
            "input {INPUT:?} must be float32, but it is {ty}"
        )));
    }
    if shape.len() != 4 {
        return Err(violation(format!(
            "input {INPUT:?} must have rank 4 [N,3,H,W], but its shape is {} (rank {})",
            dims_text(shape),
            shape.len()
        )));
    }
    if shape[1] != 3 {
        return Err(violation(format!(
            "input {INPUT:?} must have 3 channels (RGB) in dimension 1 of [N,3,H,W], but its shape is {}",
            dims_text(shape)
        )));
    }
    let fixed_batch = match shape[0] {
        d if d < 0 => None,
        1 => Some(1),
        d => {
            return Err(violation(format!(
                "input {INPUT:?} must have a dynamic batch dimension (or 1), but it is fixed at {d}"
            )));
        }
    };

    // --- outputs ---------------------------------------------------------------------------
    let outputs = session.outputs();
    let out_names: Vec<&str> = outputs.iter().map(|o| o.name()).collect();
    for (name, width, meaning) in [(POSITION, 3, "x,y,z"), (ORIENTATION, 4, "qw,qx,qy,qz")] {
        let Some(outlet) = outputs.iter().find(|o| o.name() == name) else {
            return Err(violation(format!(
                "the model must have an output named {name:?} [N,{width}] ({meaning}); its outputs are {out_names:?}"
            )));
        };
        let (ty, shape) = tensor_of(&format!("output {name:?}"), outlet.dtype())?;
        if ty != TensorElementType::Float32 {
            return Err(violation(format!(
                "output {name:?} must be float32, but it is {ty}"
            )));
        }
        if shape.len() != 2 || shape[1] != width {
            return Err(violation(format!(
                "output {name:?} must have shape [N,{width}] ({meaning}), but its shape is {}",
                dims_text(shape)
            )));
        }
    }

    // --- input size ------------------------------------------------------------------------
    let from_meta = input_size_from_metadata(&prop)?;
    let from_shape = match (shape[2], shape[3]) {
        (h, w) if h > 0 && w > 0 => Some((w as u32, h as u32)),
        (h, w) if h < 0 && w < 0 => None,
        _ => {
            return Err(violation(format!(
                "input {INPUT:?} must have both H and W fixed or both dynamic, but its shape is {}",
                dims_text(shape)
            )));
        }
    };
    let (input_width, input_height) = match (from_meta, from_shape) {
        (Some(m), Some(s)) if m != s => {
            return Err(violation(format!(
                "metadata says the input is {}x{} (WxH), but input {INPUT:?} has the static shape {}",
                m.0,
                m.1,
                dims_text(shape)
            )));
        }
        (Some(m), _) => m,
        (None, Some(s)) => s,
        (None, None) => (DEFAULT_INPUT_SIZE, DEFAULT_INPUT_SIZE),
    };
    for (side, value) in [("width", input_width), ("height", input_height)] {
        if !(MIN_SIDE..=MAX_SIDE).contains(&value) {
            return Err(violation(format!(
                "the input {side} must be {MIN_SIDE}..={MAX_SIDE} pixels, but it is {value}"
            )));
        }
    }

    // --- normalisation ---------------------------------------------------------------------
    let mean = channel_triplet(&prop, KEY_MEAN, IMAGENET_MEAN, false)?;
    let std = channel_triplet(&prop, KEY_STD, IMAGENET_STD, true)?;

    Ok(ModelInfo {
        contract: CONTRACT.to_owned(),
        input_width,
        input_height,
        mean,
        std,
        metadata,
        fixed_batch,
    })
}

/// `(width, height)` from `bimloc.input_size` and/or `bimloc.input_width` + `bimloc.input_height`.
fn input_size_from_metadata<'a>(
    prop: &impl Fn(&str) -> Option<&'a str>,
) -> Result<Option<(u32, u32)>, ContractError> {
    let side = |key: &str| -> Result<Option<u32>, ContractError> {
        prop(key)
            .map(|v| {
                v.parse::<u32>().map_err(|_| {
                    violation(format!(
                        "metadata {key} must be a whole number of pixels, but it is {v:?}"
                    ))
                })
            })
            .transpose()
    };
    let size = prop(KEY_INPUT_SIZE)
        .map(|v| {
            let parsed = v
                .split_once(['x', 'X'])
                .and_then(|(w, h)| Some((w.trim().parse().ok()?, h.trim().parse().ok()?)));
            parsed.ok_or_else(|| {
                violation(format!(
                    "metadata {KEY_INPUT_SIZE} must be WIDTHxHEIGHT (e.g. \"224x224\"), but it is {v:?}"
                ))
            })
        })
        .transpose()?;
    let pair = match (side(KEY_INPUT_WIDTH)?, side(KEY_INPUT_HEIGHT)?) {
        (Some(w), Some(h)) => Some((w, h)),
        (None, None) => None,
        _ => {
            return Err(violation(format!(
                "metadata must give both {KEY_INPUT_WIDTH} and {KEY_INPUT_HEIGHT}, or neither"
            )));
        }
    };
    match (size, pair) {
        (Some(s), Some(p)) if s != p => Err(violation(format!(
            "metadata {KEY_INPUT_SIZE} ({}x{}) and {KEY_INPUT_WIDTH}/{KEY_INPUT_HEIGHT} ({}x{}) disagree",
            s.0, s.1, p.0, p.1
        ))),
        (s, p) => Ok(s.or(p)),
    }
}

/// Three finite numbers from a JSON array (`[0.485, 0.456, 0.406]`) or a comma-separated list.
fn channel_triplet<'a>(
    prop: &impl Fn(&str) -> Option<&'a str>,
    key: &str,
    default: [f32; 3],
    positive: bool,
) -> Result<[f32; 3], ContractError> {
    let Some(text) = prop(key) else {
        return Ok(default);
    };
    let inner = text
        .strip_prefix('[')
        .and_then(|t| t.strip_suffix(']'))
        .unwrap_or(text);
    let values: Option<Vec<f32>> = inner
        .split(',')
        .map(|v| v.trim().parse::<f32>().ok())
        .collect();
    let bad = || {
        violation(format!(
            "metadata {key} must be three {}numbers, e.g. \"[{}, {}, {}]\", but it is {text:?}",
            if positive { "positive " } else { "" },
            default[0],
            default[1],
            default[2]
        ))
    };
    let values = values.ok_or_else(bad)?;
    let triplet: [f32; 3] = values.try_into().map_err(|_| bad())?;
    if triplet
        .iter()
        .any(|v| !v.is_finite() || (positive && *v <= 0.0))
    {
        return Err(bad());
    }
    Ok(triplet)
}

/// The wire-level shape of an ONNX file: a protobuf `ModelProto` with an `ir_version` and a
/// `graph`. Walks the top-level fields only; `Err` says why the bytes are not ONNX.
pub(crate) fn sniff_onnx(bytes: &[u8]) -> Result<OnnxHeader, String> {
    if bytes.is_empty() {
        return Err("the file is empty".into());
    }
    let mut pos = 0usize;
    let mut header = OnnxHeader::default();
    let mut has_graph = false;
    while pos < bytes.len() {
        let key = varint(bytes, &mut pos).ok_or("a protobuf field key is cut off")?;
        let field = key >> 3;
        let wire = key & 7;
        if field == 0 {
            return Err(format!("byte {pos}: protobuf field number 0"));
        }
        match wire {
            0 => {
                let v = varint(bytes, &mut pos).ok_or("a protobuf varint is cut off")?;
                if field == 1 {
                    header.ir_version = Some(v);
                }
            }
            1 => {
                pos = pos
                    .checked_add(8)
                    .filter(|p| *p <= bytes.len())
                    .ok_or("cut off")?
            }
            5 => {
                pos = pos
                    .checked_add(4)
                    .filter(|p| *p <= bytes.len())
                    .ok_or("cut off")?
            }
            2 => {
                let len = varint(bytes, &mut pos).ok_or("a protobuf length is cut off")?;
                let end = usize::try_from(len)
                    .ok()
                    .and_then(|l| pos.checked_add(l))
                    .filter(|e| *e <= bytes.len())
                    .ok_or_else(|| {
                        format!("byte {pos}: a protobuf field runs past the end of the file")
                    })?;
                match field {
                    7 => has_graph = true,
                    8 => header.opset_imports += 1,
                    _ => {}
                }
                pos = end;
            }
            w => {
                return Err(format!(
                    "byte {pos}: protobuf wire type {w} is not valid here"
                ));
            }
        }
    }
    if header.ir_version.is_none() {
        return Err("it has no ir_version (field 1 of ModelProto)".into());
    }
    if !has_graph {
        return Err("it has no graph (field 7 of ModelProto)".into());
    }
    Ok(header)
}

/// What [`sniff_onnx`] read.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub(crate) struct OnnxHeader {
    pub ir_version: Option<u64>,
    pub opset_imports: usize,
}

fn varint(bytes: &[u8], pos: &mut usize) -> Option<u64> {
    let mut value = 0u64;
    for shift in (0..64).step_by(7) {
        let b = *bytes.get(*pos)?;
        *pos += 1;
        value |= u64::from(b & 0x7f) << shift;
        if b & 0x80 == 0 {
            return Some(value);
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn random_bytes_are_not_onnx() {
        assert!(sniff_onnx(b"").is_err());
        assert!(sniff_onnx(b"not an onnx file at all, just text").is_err());
        assert!(sniff_onnx(&[0xff; 64]).is_err());
        let jpeg = [0xff, 0xd8, 0xff, 0xe0, 0x00, 0x10, b'J', b'F', b'I', b'F'];
        assert!(sniff_onnx(&jpeg).is_err());
    }

    #[test]
    fn a_minimal_model_proto_sniffs() {
        // ir_version = 8, opset_import {version 17}, graph {} (empty).
        let bytes = [0x08, 0x08, 0x42, 0x02, 0x10, 0x11, 0x3a, 0x00];
        let header = sniff_onnx(&bytes).unwrap();
        assert_eq!(header.ir_version, Some(8));
        assert_eq!(header.opset_imports, 1);
    }

    #[test]
    fn metadata_triplets_and_sizes_parse() {
        let props = [
            (KEY_MEAN, "[0.5, 0.5, 0.5]"),
            (KEY_STD, "0.25,0.25,0.25"),
            (KEY_INPUT_SIZE, "320x240"),
        ];
        let prop = |k: &str| props.iter().find(|(key, _)| *key == k).map(|(_, v)| *v);
        assert_eq!(
            channel_triplet(&prop, KEY_MEAN, IMAGENET_MEAN, false).unwrap(),
            [0.5; 3]
        );
        assert_eq!(
            channel_triplet(&prop, KEY_STD, IMAGENET_STD, true).unwrap(),
            [0.25; 3]
        );
        assert_eq!(input_size_from_metadata(&prop).unwrap(), Some((320, 240)));
        let none = |_: &str| None;
        assert_eq!(
            channel_triplet(&none, KEY_MEAN, IMAGENET_MEAN, false).unwrap(),
            IMAGENET_MEAN
        );
        let bad = |k: &str| (k == KEY_STD).then_some("[0.2, 0, 0.2]");
        let err = channel_triplet(&bad, KEY_STD, IMAGENET_STD, true).unwrap_err();
        assert!(err.to_string().contains("bimloc.std"), "{err}");
    }
}
