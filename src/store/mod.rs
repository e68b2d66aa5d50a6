//! SQLite storage: the pool, migrations, start-up recovery, and queries per table.
//!
//! Queries are runtime-checked (`query_as` + `bind`), so building never needs a database.
//! Times are RFC 3339 UTC text with milliseconds (see [`now`]).

pub mod bim;
pub mod jobs;
pub mod keyframes;
pub mod localizations;
pub mod models;
pub mod projects;

use std::path::Path;
use std::time::Duration;

use anyhow::Context;
use sqlx::SqlitePool;
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use time::OffsetDateTime;
use time::macros::format_description;

/// The database handle every store function takes.
pub type Pool = SqlitePool;

/// Opens (creating it if missing) the database file with WAL, foreign keys on and a busy
/// timeout, and runs the migrations in `migrations/`.
pub async fn open(path: &Path) -> anyhow::Result<Pool> {
    let options = SqliteConnectOptions::new()
        .filename(path)
        .create_if_missing(true)
        .journal_mode(SqliteJournalMode::Wal)
        .synchronous(SqliteSynchronous::Normal)
        .foreign_keys(true)
        .busy_timeout(Duration::from_secs(10));
    let pool = SqlitePoolOptions::new()
        .max_connections(8)
        .connect_with(options)
        .await
        .with_context(|| format!("opening database {}", path.display()))?;
    sqlx::migrate!()
        .run(&pool)
        .await
        .with_context(|| format!("migrating database {}", path.display()))?;
    Ok(pool)
}

/// What start-up recovery cleaned up.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Recovered {
    /// Jobs that were queued or running when the process stopped; now `failed` / `interrupted`.
    pub interrupted_jobs: u64,
    /// Staging keyframe sets left by interrupted imports; deleted with their rows.
    pub staging_sets: u64,
}

/// Crash recovery, run at start-up before serving: no job survives a restart, and no staging
/// keyframe set either (an import writes a staging set and activates it in one transaction, so
/// a staging set at start-up is always the remains of an interrupted import).
pub async fn recover(pool: &Pool) -> Result<Recovered, sqlx::Error> {
    let interrupted_jobs = jobs::fail_unfinished(pool).await?;
    let staging_sets = sqlx::query("delete from keyframe_set where state = 'staging'")
        .execute(pool)
        .await?
        .rows_affected();
    Ok(Recovered {
        interrupted_jobs,
        staging_sets,
    })
}

/// Whether `err` is SQLite's "busy" or "locked" (another connection held the lock past the
/// busy timeout), or the pool had no connection to give in time: worth retrying later.
pub fn is_busy(err: &sqlx::Error) -> bool {
    match err {
        sqlx::Error::PoolTimedOut => true,
        sqlx::Error::Database(db) => db
            .code()
            .and_then(|c| c.parse::<i32>().ok())
            // Extended result codes keep the primary code in the low byte.
            .is_some_and(|c| matches!(c & 0xff, 5 | 6)),
        _ => false,
    }
}

/// Whether `err` is a foreign-key violation (the row written refers to one deleted meanwhile).
pub fn is_foreign_key_violation(err: &sqlx::Error) -> bool {
    matches!(err, sqlx::Error::Database(db) if db.is_foreign_key_violation())
}

/// Checks that the database answers (for `/readyz`).
pub async fn ping(pool: &Pool) -> Result<(), sqlx::Error> {
    sqlx::query("select 1").execute(pool).await.map(|_| ())
}

/// Now, as the RFC 3339 UTC text with milliseconds stored everywhere.
pub fn now() -> String {
    format_time(OffsetDateTime::now_utc())
}

/// Formats a time as stored: `2026-12-12T08:42:39.123Z`.
pub fn format_time(t: OffsetDateTime) -> String {
    let t = t.to_offset(time::UtcOffset::UTC);
    t.format(format_description!(
        "[year]-[month]-[day]T[hour]:[minute]:[second].[subsecond digits:3]Z"
    ))
    .expect("formatting a UTC time cannot fail")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn time_format_is_rfc3339_utc_millis() {
        let t = time::macros::datetime!(2026-12-12 08:42:39.123456 +02:00);
        assert_eq!(format_time(t), "2026-12-12T06:42:39.123Z");
    }
}
