//! The project's PoseNet model: the `model` table (one ONNX file per project; a new upload
//! replaces it).
//!
//! The `metadata` column holds JSON `{"mean": [r, g, b], "std": [r, g, b], "properties":
//! {key: value, ...}}`: the normalisation the model was checked with and every metadata property
//! of the ONNX file.

use serde::Serialize;

use super::{Pool, now, projects};

/// A checked model to store.
#[derive(Debug, Clone)]
pub struct NewModel<'a> {
    pub file_name: &'a str,
    pub sha256: &'a str,
    pub contract: &'a str,
    pub input_width: u32,
    pub input_height: u32,
    pub mean: [f32; 3],
    pub std: [f32; 3],
    /// Every metadata property of the ONNX file.
    pub properties: &'a serde_json::Map<String, serde_json::Value>,
    pub onnx: &'a [u8],
}

/// The project's model as the API shows it (`GET /v1/projects/{project}/model`), without its
/// bytes.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Model {
    pub file_name: String,
    /// Lower-case hex SHA-256 of the ONNX file.
    pub sha256: String,
    pub size_bytes: u64,
    /// e.g. `posenet-v1`.
    pub contract: String,
    pub input_width: u32,
    pub input_height: u32,
    /// Per-channel RGB mean (0..1 scale) the input is normalised with.
    pub mean: [f32; 3],
    /// Per-channel RGB standard deviation (0..1 scale).
    pub std: [f32; 3],
    /// Every metadata property of the ONNX file (string values).
    pub metadata: serde_json::Map<String, serde_json::Value>,
    pub uploaded_at: String,
}

/// The stored ONNX file with its sha256 (what the model cache is keyed by).
#[derive(Debug, Clone, sqlx::FromRow)]
pub struct ModelBytes {
    pub sha256: String,
    pub onnx: Vec<u8>,
}

#[derive(sqlx::FromRow)]
struct ModelRow {
    file_name: String,
    sha256: String,
    size_bytes: i64,
    contract: String,
    input_width: i64,
    input_height: i64,
    metadata: String,
    uploaded_at: String,
}

/// The `metadata` column's JSON.
#[derive(serde::Deserialize, Serialize)]
struct StoredMetadata {
    mean: [f32; 3],
    std: [f32; 3],
    #[serde(default)]
    properties: serde_json::Map<String, serde_json::Value>,
}

impl TryFrom<ModelRow> for Model {
    type Error = sqlx::Error;

    fn try_from(r: ModelRow) -> Result<Model, sqlx::Error> {
        let meta: StoredMetadata =
            serde_json::from_str(&r.metadata).map_err(|e| sqlx::Error::ColumnDecode {
                index: "metadata".into(),
                source: Box::new(e),
            })?;
        Ok(Model {
            file_name: r.file_name,
            sha256: r.sha256,
            size_bytes: r.size_bytes.max(0) as u64,
            contract: r.contract,
            input_width: r.input_width.clamp(0, u32::MAX as i64) as u32,
            input_height: r.input_height.clamp(0, u32::MAX as i64) as u32,
            mean: meta.mean,
            std: meta.std,
            metadata: meta.properties,
            uploaded_at: r.uploaded_at,
        })
    }
}

/// Stores (or replaces) the project's model, in one transaction with the project's
/// `updated_at`.
pub async fn put(pool: &Pool, project_id: &str, model: &NewModel<'_>) -> Result<(), sqlx::Error> {
    let metadata = serde_json::to_string(&StoredMetadata {
        mean: model.mean,
        std: model.std,
        properties: model.properties.clone(),
    })
    .map_err(|e| sqlx::Error::Encode(Box::new(e)))?;
    let mut tx = super::begin(pool).await?;
    sqlx::query(
        "insert into model (project_id, file_name, sha256, size_bytes, contract, input_width, \
         input_height, metadata, onnx, uploaded_at) values ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10) \
         on conflict (project_id) do update set file_name = excluded.file_name, \
         sha256 = excluded.sha256, size_bytes = excluded.size_bytes, \
         contract = excluded.contract, input_width = excluded.input_width, \
         input_height = excluded.input_height, metadata = excluded.metadata, \
         onnx = excluded.onnx, uploaded_at = excluded.uploaded_at",
    )
    .bind(project_id)
    .bind(model.file_name)
    .bind(model.sha256)
    .bind(model.onnx.len() as i64)
    .bind(model.contract)
    .bind(i64::from(model.input_width))
    .bind(i64::from(model.input_height))
    .bind(metadata)
    .bind(model.onnx)
    .bind(now())
    .execute(&mut *tx)
    .await?;
    projects::touch(&mut *tx, project_id).await?;
    tx.commit().await
}

/// The project's model, without its bytes, if it has one.
pub async fn get(pool: &Pool, project_id: &str) -> Result<Option<Model>, sqlx::Error> {
    let row: Option<ModelRow> = sqlx::query_as(
        "select file_name, sha256, size_bytes, contract, input_width, input_height, metadata, \
         uploaded_at from model where project_id = $1",
    )
    .bind(project_id)
    .fetch_optional(pool)
    .await?;
    row.map(Model::try_from).transpose()
}

/// The sha256 of the project's model, if it has one (cheap: a cache hit needs no bytes).
pub async fn sha256(pool: &Pool, project_id: &str) -> Result<Option<String>, sqlx::Error> {
    let row: Option<(String,)> = sqlx::query_as("select sha256 from model where project_id = $1")
        .bind(project_id)
        .fetch_optional(pool)
        .await?;
    Ok(row.map(|r| r.0))
}

/// Whether any project's model is the ONNX file with this sha256.
pub async fn in_use(pool: &Pool, sha256: &str) -> Result<bool, sqlx::Error> {
    let row: Option<(i32,)> = sqlx::query_as("select 1 from model where sha256 = $1 limit 1")
        .bind(sha256)
        .fetch_optional(pool)
        .await?;
    Ok(row.is_some())
}

/// The project's ONNX file and its sha256, if it has one.
pub async fn get_bytes(pool: &Pool, project_id: &str) -> Result<Option<ModelBytes>, sqlx::Error> {
    sqlx::query_as("select sha256, onnx from model where project_id = $1")
        .bind(project_id)
        .fetch_optional(pool)
        .await
}
