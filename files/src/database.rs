//! The SQLite database a service keeps (the trainer's jobs and episodes,
//! the registry's versions and history), opened one way: created if
//! missing, write-ahead log, every commit synced to the disk (a recorded
//! commit position or deployment must survive a power cut, not only a
//! crash), and a writer waiting up to [`BUSY_TIMEOUT`] for another. Each
//! service then runs its own migrations (`sqlx::migrate!` reads them from
//! the calling crate).

use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use std::path::Path;
use std::time::Duration;

/// How long a connection waits for another's write lock before failing.
pub const BUSY_TIMEOUT: Duration = Duration::from_secs(10);

/// Opens (creating) the database at `path` with a pool of at most
/// `connections`; `foreign_keys` turns SQLite's foreign-key checks on.
pub async fn open_durable(
    path: &Path,
    connections: u32,
    foreign_keys: bool,
) -> Result<SqlitePool, sqlx::Error> {
    let options = SqliteConnectOptions::new()
        .filename(path)
        .create_if_missing(true)
        .journal_mode(SqliteJournalMode::Wal)
        .synchronous(SqliteSynchronous::Full)
        .foreign_keys(foreign_keys)
        .busy_timeout(BUSY_TIMEOUT);
    SqlitePoolOptions::new()
        .max_connections(connections)
        .connect_with(options)
        .await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_database_is_created_durable_and_reopened() {
        let runtime = tokio_runtime();
        runtime.block_on(async {
            let directory = tempfile::tempdir().unwrap();
            let path = directory.path().join("state.sqlite");
            let pool = open_durable(&path, 2, true).await.unwrap();
            let mode: String = sqlx::query_scalar("PRAGMA journal_mode")
                .fetch_one(&pool)
                .await
                .unwrap();
            assert_eq!(mode, "wal");
            // FULL is 2.
            let synchronous: i64 = sqlx::query_scalar("PRAGMA synchronous")
                .fetch_one(&pool)
                .await
                .unwrap();
            assert_eq!(synchronous, 2);
            let foreign_keys: i64 = sqlx::query_scalar("PRAGMA foreign_keys")
                .fetch_one(&pool)
                .await
                .unwrap();
            assert_eq!(foreign_keys, 1);
            sqlx::query("CREATE TABLE kept (value INTEGER)")
                .execute(&pool)
                .await
                .unwrap();
            sqlx::query("INSERT INTO kept VALUES (7)")
                .execute(&pool)
                .await
                .unwrap();
            pool.close().await;
            let again = open_durable(&path, 1, false).await.unwrap();
            let value: i64 = sqlx::query_scalar("SELECT value FROM kept")
                .fetch_one(&again)
                .await
                .unwrap();
            assert_eq!(value, 7);
        });
    }

    fn tokio_runtime() -> tokio::runtime::Runtime {
        tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap()
    }
}
