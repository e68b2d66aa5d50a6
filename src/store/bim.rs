//! The project's BIM model: the `bim_model` table (one IFC file per project).

use super::{Pool, now, projects};

/// An IFC file to store, with what its STEP header says.
#[derive(Debug, Clone)]
pub struct NewBim<'a> {
    pub file_name: &'a str,
    pub sha256: &'a str,
    pub schema: &'a str,
    pub originating_system: Option<&'a str>,
    pub content: &'a [u8],
}

/// Stores (or replaces) the project's IFC file, in one transaction with the project's
/// `updated_at`.
pub async fn put(pool: &Pool, project_id: &str, bim: &NewBim<'_>) -> Result<(), sqlx::Error> {
    let mut tx = super::begin(pool).await?;
    sqlx::query(
        "insert into bim_model (project_id, file_name, sha256, size_bytes, schema_name, \
         originating_system, content, uploaded_at) values ($1, $2, $3, $4, $5, $6, $7, $8) \
         on conflict (project_id) do update set file_name = excluded.file_name, \
         sha256 = excluded.sha256, size_bytes = excluded.size_bytes, \
         schema_name = excluded.schema_name, originating_system = excluded.originating_system, \
         content = excluded.content, uploaded_at = excluded.uploaded_at",
    )
    .bind(project_id)
    .bind(bim.file_name)
    .bind(bim.sha256)
    .bind(bim.content.len() as i64)
    .bind(bim.schema)
    .bind(bim.originating_system)
    .bind(bim.content)
    .bind(now())
    .execute(&mut *tx)
    .await?;
    projects::touch(&mut *tx, project_id).await?;
    tx.commit().await
}

/// The stored IFC file: name, sha256 and bytes.
#[derive(Debug, Clone, sqlx::FromRow)]
pub struct BimFile {
    pub file_name: String,
    pub sha256: String,
    pub content: Vec<u8>,
}

/// The project's IFC file, if it has one.
pub async fn get_file(pool: &Pool, project_id: &str) -> Result<Option<BimFile>, sqlx::Error> {
    sqlx::query_as("select file_name, sha256, content from bim_model where project_id = $1")
        .bind(project_id)
        .fetch_optional(pool)
        .await
}

/// The sha256 of the project's IFC file, if it has one (imports compare it with their manifest).
pub async fn sha256(pool: &Pool, project_id: &str) -> Result<Option<String>, sqlx::Error> {
    let row: Option<(String,)> =
        sqlx::query_as("select sha256 from bim_model where project_id = $1")
            .bind(project_id)
            .fetch_optional(pool)
            .await?;
    Ok(row.map(|r| r.0))
}
