//! The localization history of a project.

use sqlx::Row;

use super::{Pool, now};

/// Stores a localize answer (with its inlier matches) as `id`, and the photo's thumbnail.
pub async fn insert(
    pool: &Pool,
    id: &str,
    project_id: &str,
    refined: bool,
    result: &serde_json::Value,
    thumbnail: Option<&[u8]>,
) -> Result<(), sqlx::Error> {
    let created_at = result
        .get("created_at")
        .and_then(|v| v.as_str())
        .map(str::to_owned)
        .unwrap_or_else(now);
    sqlx::query(
        "insert into localization (id, project_id, created_at, refined, result, thumbnail) values ($1, $2, $3, $4, $5, $6)",
    )
    .bind(id)
    .bind(project_id)
    .bind(&created_at)
    .bind(refined as i64)
    .bind(result.to_string())
    .bind(thumbnail)
    .execute(pool)
    .await?;
    Ok(())
}

/// A stored answer, as it was given plus its match details (`matches`, `image_width`, ...).
fn from_row(row: &sqlx::any::AnyRow) -> serde_json::Value {
    serde_json::from_str(row.get::<&str, _>("result")).unwrap_or_default()
}

/// The newest localizations first: at most `limit`, older than the `before` id's time when given.
pub async fn list(
    pool: &Pool,
    project_id: &str,
    before: Option<&str>,
    limit: i64,
) -> Result<Vec<serde_json::Value>, sqlx::Error> {
    let rows = sqlx::query(
        "select result from localization
         where project_id = $1
           and ($2 is null or (created_at, id) < (select created_at, id from localization where id = $2))
         order by created_at desc, id desc limit $3",
    )
    .bind(project_id)
    .bind(before)
    .bind(limit)
    .fetch_all(pool)
    .await?;
    Ok(rows.iter().map(from_row).collect())
}

/// One localization of the project.
pub async fn get(
    pool: &Pool,
    project_id: &str,
    id: &str,
) -> Result<Option<serde_json::Value>, sqlx::Error> {
    let row = sqlx::query(
        "select result from localization
         where project_id = $1 and id = $2",
    )
    .bind(project_id)
    .bind(id)
    .fetch_optional(pool)
    .await?;
    Ok(row.as_ref().map(from_row))
}

/// The JPEG thumbnail of one localization's photo.
pub async fn thumbnail(
    pool: &Pool,
    project_id: &str,
    id: &str,
) -> Result<Option<Vec<u8>>, sqlx::Error> {
    sqlx::query_scalar::<_, Option<Vec<u8>>>(
        "select thumbnail from localization where project_id = $1 and id = $2",
    )
    .bind(project_id)
    .bind(id)
    .fetch_optional(pool)
    .await
    .map(Option::flatten)
}
