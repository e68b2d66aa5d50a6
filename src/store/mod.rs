//! Storage: the pool, migrations, start-up recovery, and queries per table, on SQLite (one
//! file, the default) or PostgreSQL (shared by replicas).
//!
//! One pool type serves both engines: sqlx's `Any` driver, which covers every type the schema
//! uses (64-bit integers, doubles, text, blobs as `bytea`). The SQL is written once, with `$N`
//! placeholders (both engines take them) and nothing engine-specific except where [`Engine`] is
//! matched: opening, `begin immediate` on SQLite, and the start-up recovery of a single-process
//! store. The schema is the same in both (`migrations/sqlite/`, `migrations/postgres/`: same
//! versions, same columns; the types differ where the engines name them differently).
//!
//! Queries are runtime-checked (`query_as` + `bind`), so building never needs a database.
//! Times are RFC 3339 UTC text with milliseconds (see [`now`]).

pub mod bim;
pub mod jobs;
pub mod keyframes;
pub mod localizations;
pub mod models;
pub mod projects;

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::Duration;

use anyhow::Context;
use sqlx::any::AnyPoolOptions;
use sqlx::{ConnectOptions, Executor};
use time::OffsetDateTime;
use time::macros::format_description;

/// The database handle every store function takes (either engine; see [`engine`]).
pub type Pool = sqlx::AnyPool;

/// A transaction on either engine.
pub type Transaction = sqlx::Transaction<'static, sqlx::Any>;

/// Which database engine a pool talks to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Engine {
    /// One file, one process (`--db ./bimloc.db`, `sqlite://...`).
    Sqlite,
    /// A server that replicas share (`postgres://...`).
    Postgres,
}

/// The engine of `pool`.
pub fn engine(pool: &Pool) -> Engine {
    match pool.connect_options().database_url.scheme() {
        "sqlite" => Engine::Sqlite,
        _ => Engine::Postgres,
    }
}

/// Where the database is: what `--db` / `BIMLOC_DB` takes. A path or `sqlite://PATH` is a SQLite
/// file (created on first open); `postgres://user[:password]@host[:port]/db` (or
/// `postgresql://`) is a PostgreSQL database, which must exist (the schema is created in it).
#[derive(Clone, PartialEq, Eq)]
pub enum Location {
    Sqlite(PathBuf),
    /// The connection URL, as given.
    Postgres(String),
}

impl Location {
    /// The engine this location is opened with.
    pub fn engine(&self) -> Engine {
        match self {
            Location::Sqlite(_) => Engine::Sqlite,
            Location::Postgres(_) => Engine::Postgres,
        }
    }
}

impl FromStr for Location {
    type Err = std::convert::Infallible;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(
            if s.starts_with("postgres://") || s.starts_with("postgresql://") {
                Location::Postgres(s.to_string())
            } else if let Some(path) = s.strip_prefix("sqlite://").or(s.strip_prefix("sqlite:")) {
                Location::Sqlite(PathBuf::from(path))
            } else {
                Location::Sqlite(PathBuf::from(s))
            },
        )
    }
}

impl From<PathBuf> for Location {
    fn from(path: PathBuf) -> Self {
        Location::Sqlite(path)
    }
}

impl From<&Path> for Location {
    fn from(path: &Path) -> Self {
        Location::Sqlite(path.to_path_buf())
    }
}

impl From<&str> for Location {
    fn from(s: &str) -> Self {
        s.parse().unwrap_or_else(|never| match never {})
    }
}

/// The path, or the URL without its password (safe to log).
impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Location::Sqlite(path) => write!(f, "{}", path.display()),
            Location::Postgres(url) => match url::Url::parse(url) {
                Ok(mut u) if u.password().is_some() => {
                    let _ = u.set_password(Some("***"));
                    write!(f, "{u}")
                }
                Ok(u) => write!(f, "{u}"),
                Err(_) => write!(f, "(a postgres URL that does not parse)"),
            },
        }
    }
}

impl fmt::Debug for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{self}")
    }
}

/// Connections per pool.
const MAX_CONNECTIONS: u32 = 8;

/// Opens the database at `location` and runs the migrations of its engine. A SQLite file is
/// created if missing and opened with WAL, foreign keys on, `synchronous = normal` and a busy
/// timeout; a PostgreSQL database must exist (replicas starting together migrate one at a time:
/// sqlx holds an advisory lock while migrating).
pub async fn open(location: &Location) -> anyhow::Result<Pool> {
    sqlx::any::install_default_drivers();
    let pool = match location {
        Location::Sqlite(path) => {
            let url = sqlx::sqlite::SqliteConnectOptions::new()
                .filename(path)
                .create_if_missing(true)
                .foreign_keys(true)
                .to_url_lossy();
            let pool = AnyPoolOptions::new()
                .max_connections(MAX_CONNECTIONS)
                .after_connect(|conn, _meta| {
                    Box::pin(async move {
                        for pragma in [
                            "pragma journal_mode = wal",
                            "pragma synchronous = normal",
                            "pragma foreign_keys = on",
                            "pragma busy_timeout = 10000",
                        ] {
                            conn.execute(pragma).await?;
                        }
                        Ok(())
                    })
                })
                .connect(url.as_str())
                .await
                .with_context(|| format!("opening database {location}"))?;
            sqlx::migrate!("migrations/sqlite")
                .run(&pool)
                .await
                .with_context(|| format!("migrating database {location}"))?;
            pool
        }
        Location::Postgres(url) => {
            let pool = AnyPoolOptions::new()
                .max_connections(MAX_CONNECTIONS)
                .acquire_timeout(Duration::from_secs(10))
                .connect(url)
                .await
                .with_context(|| format!("connecting to {location}"))?;
            sqlx::migrate!("migrations/postgres")
                .run(&pool)
                .await
                .with_context(|| format!("migrating database {location}"))?;
            pool
        }
    };
    Ok(pool)
}

/// Starts a transaction: on SQLite with `begin immediate` (it takes the write lock at once, so
/// two writers never deadlock upgrading a read lock); on PostgreSQL a plain `begin`.
pub async fn begin(pool: &Pool) -> Result<Transaction, sqlx::Error> {
    match engine(pool) {
        Engine::Sqlite => pool.begin_with("begin immediate").await,
        Engine::Postgres => pool.begin().await,
    }
}

/// What recovery cleaned up.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Recovered {
    /// Jobs whose replica is gone (on SQLite at start-up: every unfinished job with an owner)
    /// that could not be run again (no complete stored upload, or run too often); now `failed` /
    /// `interrupted`.
    pub interrupted_jobs: u64,
    /// Jobs whose replica is gone that went back to the queue, to be run again from their stored
    /// upload by any replica.
    pub requeued_jobs: u64,
    /// Staging keyframe sets of those jobs (on SQLite at start-up: every staging set); deleted
    /// with their rows.
    pub staging_sets: u64,
}

impl Recovered {
    fn add(self, other: Recovered) -> Recovered {
        Recovered {
            interrupted_jobs: self.interrupted_jobs + other.interrupted_jobs,
            requeued_jobs: self.requeued_jobs + other.requeued_jobs,
            staging_sets: self.staging_sets + other.staging_sets,
        }
    }
}

/// Crash recovery, run at start-up before serving.
///
/// A SQLite file belongs to one process, so at start-up no job and no staging keyframe set can
/// be alive: every job with an owner is treated as one whose lease expired (put back in the
/// queue when its upload is stored, else failed with code `interrupted`, as [`reap`] does), and
/// every staging set is deleted (an import writes a staging set and activates it in one
/// transaction, so one left at start-up is always the remains of an interrupted import). A
/// PostgreSQL database is shared by replicas that may be importing right now: only the jobs
/// whose lease has expired are taken back, as [`reap`] does.
pub async fn recover(pool: &Pool) -> Result<Recovered, sqlx::Error> {
    match engine(pool) {
        Engine::Sqlite => {
            let mut recovered = reap_before(pool, i64::MAX).await?;
            recovered.staging_sets +=
                sqlx::query("delete from keyframe_set where state = 'staging'")
                    .execute(pool)
                    .await?
                    .rows_affected();
            Ok(recovered)
        }
        Engine::Postgres => reap(pool).await,
    }
}

/// Takes back the jobs of replicas that are gone: every unfinished job with an owner whose
/// lease expired goes back to the queue when its upload is stored and it has run fewer than
/// [`jobs::MAX_ATTEMPTS`] times, and fails with code `interrupted` otherwise; either way the
/// staging set it was writing is deleted, one transaction per job. Every replica runs this every
/// third of a lease (and at start-up); two replicas reaping at once take each job back once.
pub async fn reap(pool: &Pool) -> Result<Recovered, sqlx::Error> {
    reap_before(pool, now_ms()).await
}

/// [`reap`] for the leases that ended before `cutoff_ms`.
async fn reap_before(pool: &Pool, cutoff_ms: i64) -> Result<Recovered, sqlx::Error> {
    let mut recovered = Recovered::default();
    for job_id in jobs::expired(pool, cutoff_ms).await? {
        let mut tx = begin(pool).await?;
        let outcome = if jobs::requeue_expired(&mut tx, &job_id, cutoff_ms).await? {
            Recovered {
                requeued_jobs: 1,
                ..Recovered::default()
            }
        } else if jobs::fail_expired(&mut tx, &job_id, cutoff_ms).await? {
            Recovered {
                interrupted_jobs: 1,
                ..Recovered::default()
            }
        } else {
            tx.rollback().await?;
            continue;
        };
        let sets = sqlx::query("delete from keyframe_set where job_id = $1 and state = 'staging'")
            .bind(&job_id)
            .execute(&mut *tx)
            .await?
            .rows_affected();
        tx.commit().await?;
        recovered = recovered.add(Recovered {
            staging_sets: sets,
            ..outcome
        });
    }
    Ok(recovered)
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

/// Now as Unix milliseconds (job leases).
pub fn now_ms() -> i64 {
    (OffsetDateTime::now_utc().unix_timestamp_nanos() / 1_000_000) as i64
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

    #[test]
    fn locations_parse_paths_and_urls() {
        let sqlite = |p: &str| Location::Sqlite(PathBuf::from(p));
        assert_eq!(Location::from("./bimloc.db"), sqlite("./bimloc.db"));
        assert_eq!(Location::from("sqlite:///var/x.db"), sqlite("/var/x.db"));
        assert_eq!(Location::from("sqlite:x.db"), sqlite("x.db"));
        let pg = Location::from("postgres://bimloc:secret@db:5432/bimloc");
        assert_eq!(pg.engine(), Engine::Postgres);
        assert_eq!(pg.to_string(), "postgres://bimloc:***@db:5432/bimloc");
        assert_eq!(
            Location::from("postgresql://db/b").to_string(),
            "postgresql://db/b"
        );
    }
}
