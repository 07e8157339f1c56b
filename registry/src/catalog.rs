//! Models and their versions.

use crate::store::{Registry, RegistryError, audit, model_version, now_unix_ms, parse};
use sqlx::Row;
use sqlx::sqlite::{SqliteConnection, SqliteRow};
use vtp_proto::ids::{ModelName, TaskId};
use vtp_proto::registry::{Lineage, ModelSummary, ModelVersion, VersionInfo};
use vtp_proto::{ContentHash, Model, wire};

/// The artifact a version plays.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct VersionArtifact {
    /// blake3 of its bytes.
    pub(crate) hash: ContentHash,
    /// Its size.
    pub(crate) bytes: u64,
}

pub(crate) async fn version_artifact(
    connection: &mut SqliteConnection,
    model: &ModelVersion,
) -> Result<VersionArtifact, RegistryError> {
    let row = sqlx::query(
        "SELECT a.hash, a.bytes FROM versions v JOIN artifacts a ON a.hash = v.artifact
         WHERE v.model = ? AND v.version = ?",
    )
    .bind(model.name.as_str())
    .bind(i64::from(model.version))
    .fetch_optional(connection)
    .await?
    .ok_or_else(|| RegistryError::NoSuchVersion(model.clone()))?;
    Ok(VersionArtifact {
        hash: parse_hash(&row.get::<String, _>(0))?,
        bytes: row.get::<i64, _>(1) as u64,
    })
}

pub(crate) fn parse_hash(hex: &str) -> Result<ContentHash, RegistryError> {
    let corrupt = || RegistryError::Corrupt {
        what: "artifact hash",
        reason: hex.to_owned(),
    };
    if hex.len() != 64 {
        return Err(corrupt());
    }
    let mut hash = [0u8; 32];
    for (index, byte) in hash.iter_mut().enumerate() {
        *byte = u8::from_str_radix(&hex[2 * index..2 * index + 2], 16).map_err(|_| corrupt())?;
    }
    Ok(ContentHash(hash))
}

impl Registry {
    /// Registers `artifact` (an encoded [`Model`], checked strictly) as the
    /// next version of `name`, which plays `task`. The version number, the
    /// version's row and its audit entry are one transaction; the artifact
    /// file is written before it, so a crash leaves at most an unreferenced
    /// file (reused by the next registration of the same bytes).
    pub async fn register_version(
        &self,
        name: &ModelName,
        task: &TaskId,
        artifact: &[u8],
        lineage: &Lineage,
        created_by: &str,
    ) -> Result<ModelVersion, RegistryError> {
        Model::decode(artifact).map_err(RegistryError::NotAModel)?;
        let hash = self.write_artifact(artifact).await?;
        let _writer = self.inner.writer.lock().await;
        let mut transaction = self.begin_write().await?;
        let now = now_unix_ms() as i64;
        let existing_task: Option<String> =
            sqlx::query_scalar("SELECT task FROM models WHERE name = ?")
                .bind(name.as_str())
                .fetch_optional(&mut *transaction)
                .await?;
        match existing_task {
            Some(existing) => {
                let existing: TaskId = parse("task", &existing)?;
                if &existing != task {
                    return Err(RegistryError::TaskMismatch {
                        model: name.clone(),
                        task: existing,
                        requested: task.clone(),
                    });
                }
            }
            None => {
                sqlx::query(
                    "INSERT INTO models (name, task, created_unix_ms, created_by) VALUES (?, ?, ?, ?)",
                )
                .bind(name.as_str())
                .bind(task.as_str())
                .bind(now)
                .bind(created_by)
                .execute(&mut *transaction)
                .await?;
            }
        }
        self.record_artifact(&mut transaction, &hash, artifact.len() as u64)
            .await?;
        let version: i64 = sqlx::query_scalar(
            "INSERT INTO versions (model, version, artifact, lineage, created_unix_ms, created_by)
             VALUES (?1, (SELECT COALESCE(MAX(version), 0) + 1 FROM versions WHERE model = ?1),
                     ?2, ?3, ?4, ?5)
             RETURNING version",
        )
        .bind(name.as_str())
        .bind(hash.to_string())
        .bind(wire::encode(lineage))
        .bind(now)
        .bind(created_by)
        .fetch_one(&mut *transaction)
        .await?;
        let registered = model_version(name.as_str(), version)?;
        audit(
            &mut transaction,
            created_by,
            "version.register",
            &registered.to_string(),
            &format!(
                "task {task}, artifact {hash} ({} bytes), from cell {} episodes {:?}",
                artifact.len(),
                lineage.cell,
                lineage.episodes
            ),
        )
        .await?;
        transaction.commit().await?;
        Ok(registered)
    }

    /// Every model, by name.
    pub async fn models(&self) -> Result<Vec<ModelSummary>, RegistryError> {
        let rows = sqlx::query(
            "SELECT m.name, m.task, MAX(v.version), m.created_unix_ms, m.created_by
             FROM models m JOIN versions v ON v.model = m.name
             GROUP BY m.name ORDER BY m.name",
        )
        .fetch_all(self.pool())
        .await?;
        rows.iter()
            .map(|row| {
                Ok(ModelSummary {
                    name: parse("model name", &row.get::<String, _>(0))?,
                    task: parse("task", &row.get::<String, _>(1))?,
                    latest_version: row.get::<i64, _>(2) as u32,
                    created_unix_ms: row.get::<i64, _>(3) as u64,
                    created_by: row.get(4),
                })
            })
            .collect()
    }

    /// Every version of `name`, oldest first.
    pub async fn versions(&self, name: &ModelName) -> Result<Vec<VersionInfo>, RegistryError> {
        let rows = sqlx::query(&format!(
            "{VERSION_SELECT} WHERE v.model = ? ORDER BY v.version"
        ))
        .bind(name.as_str())
        .fetch_all(self.pool())
        .await?;
        if rows.is_empty() {
            return Err(RegistryError::NoSuchModel(name.clone()));
        }
        rows.iter().map(version_info).collect()
    }

    /// One version.
    pub async fn version(&self, model: &ModelVersion) -> Result<VersionInfo, RegistryError> {
        let row = sqlx::query(&format!(
            "{VERSION_SELECT} WHERE v.model = ? AND v.version = ?"
        ))
        .bind(model.name.as_str())
        .bind(i64::from(model.version))
        .fetch_optional(self.pool())
        .await?
        .ok_or_else(|| RegistryError::NoSuchVersion(model.clone()))?;
        version_info(&row)
    }
}

const VERSION_SELECT: &str = "SELECT v.model, v.version, m.task, a.hash, a.bytes, v.lineage,
        v.created_unix_ms, v.created_by
    FROM versions v JOIN models m ON m.name = v.model JOIN artifacts a ON a.hash = v.artifact";

fn version_info(row: &SqliteRow) -> Result<VersionInfo, RegistryError> {
    Ok(VersionInfo {
        model: model_version(&row.get::<String, _>(0), row.get(1))?,
        task: parse("task", &row.get::<String, _>(2))?,
        artifact_hash: parse_hash(&row.get::<String, _>(3))?,
        artifact_bytes: row.get::<i64, _>(4) as u64,
        lineage: Lineage::decode_stored(&row.get::<Vec<u8>, _>(5)).map_err(|error| {
            RegistryError::Corrupt {
                what: "lineage",
                reason: error.to_string(),
            }
        })?,
        created_unix_ms: row.get::<i64, _>(6) as u64,
        created_by: row.get(7),
    })
}
