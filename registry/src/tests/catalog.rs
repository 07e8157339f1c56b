use super::*;
use crate::RegistryError;
use crate::artifacts::artifact_location;
use crate::store::KEY_FILE;
use std::os::unix::fs::PermissionsExt;
use vtp_proto::ContentHash;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn versions_are_numbered_per_model_with_lineage_and_who_registered_them() {
    let dir = tempfile::tempdir().unwrap();
    let registry = registry_with(&dir, 2, &[]).await;
    let other = registry
        .register_version(
            &"pick".parse().unwrap(),
            &"pick".parse().unwrap(),
            &model_bytes("pick"),
            &lineage(),
            "bob",
        )
        .await
        .unwrap();
    assert_eq!(other.to_string(), "pick@1");
    let v3 = registry
        .register_version(
            &"push".parse().unwrap(),
            &"push".parse().unwrap(),
            &model_bytes("v3"),
            &lineage(),
            "carol",
        )
        .await
        .unwrap();
    assert_eq!(v3, push(3));

    let models = registry.models().await.unwrap();
    let summary: Vec<(String, u32)> = models
        .iter()
        .map(|m| (m.name.to_string(), m.latest_version))
        .collect();
    assert_eq!(summary, [("pick".into(), 1), ("push".into(), 3)]);
    let versions = registry.versions(&"push".parse().unwrap()).await.unwrap();
    assert_eq!(versions.len(), 3);
    assert_eq!(versions[2].created_by, "carol");
    assert_eq!(versions[2].lineage, lineage());
    assert_eq!(
        versions[2].artifact_hash,
        ContentHash::of(&model_bytes("v3"))
    );
    assert!(matches!(
        registry.versions(&"nope".parse().unwrap()).await,
        Err(RegistryError::NoSuchModel(_))
    ));

    let audit = registry.audit_entries(0, 100).await.unwrap();
    let registrations: Vec<(&str, &str)> = audit
        .iter()
        .filter(|entry| entry.action == "version.register")
        .map(|entry| (entry.actor.as_str(), entry.subject.as_str()))
        .collect();
    assert_eq!(
        registrations,
        [
            ("trainer", "push@1"),
            ("trainer", "push@2"),
            ("bob", "pick@1"),
            ("carol", "push@3")
        ]
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn registration_refuses_what_is_not_a_model_and_a_task_change() {
    let dir = tempfile::tempdir().unwrap();
    let registry = registry_with(&dir, 1, &[]).await;
    let not_a_model = registry
        .register_version(
            &"push".parse().unwrap(),
            &"push".parse().unwrap(),
            b"hello",
            &lineage(),
            "ada",
        )
        .await;
    assert!(
        matches!(not_a_model, Err(RegistryError::NotAModel(_))),
        "{not_a_model:?}"
    );
    let other_task = registry
        .register_version(
            &"push".parse().unwrap(),
            &"pick".parse().unwrap(),
            &model_bytes("x"),
            &lineage(),
            "ada",
        )
        .await
        .unwrap_err();
    assert!(
        other_task.to_string().contains("plays task push, not pick"),
        "{other_task}"
    );
    // Nothing of the refused registrations is visible.
    assert_eq!(
        registry
            .versions(&"push".parse().unwrap())
            .await
            .unwrap()
            .len(),
        1
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_burst_of_first_chunks_checks_the_whole_file_once() {
    let dir = tempfile::tempdir().unwrap();
    let registry = registry_with(&dir, 1, &[]).await;
    let bytes = model_bytes("v1");
    let hash = registry.put_artifact(&bytes).await.unwrap();
    let checks = || {
        registry
            .inner
            .whole_file_checks
            .load(std::sync::atomic::Ordering::Relaxed)
    };
    assert_eq!(checks(), 0);
    // Sixteen cells of a rollout ask for their first chunk at once.
    let firsts = (0..16).map(|_| {
        let registry = registry.clone();
        tokio::spawn(async move { registry.artifact_chunk(&hash, 0, 7).await })
    });
    for first in firsts {
        let chunk = first.await.unwrap().unwrap();
        assert_eq!(chunk.bytes, bytes[..7]);
    }
    assert_eq!(checks(), 1, "one check stands for the burst");
    // A later chunk is not a check; a damaged file is still found by the
    // next check once the last one has expired.
    registry.artifact_chunk(&hash, 7, 7).await.unwrap();
    assert_eq!(checks(), 1);
    registry.inner.forget_verified(&hash);
    let path = dir.path().join(artifact_location(&hash));
    let mut damaged = bytes.clone();
    damaged[3] ^= 0x10;
    std::fs::write(&path, &damaged).unwrap();
    let error = registry.artifact_chunk(&hash, 0, 7).await.unwrap_err();
    assert!(error.to_string().contains("its bytes hash to"), "{error}");
    assert_eq!(checks(), 2);
    // The failed check is not remembered: the next transfer checks again.
    assert!(registry.artifact_chunk(&hash, 0, 7).await.is_err());
    assert_eq!(checks(), 3);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn artifacts_are_content_addressed_deduplicated_and_checked_on_read() {
    let dir = tempfile::tempdir().unwrap();
    let registry = registry_with(&dir, 1, &[]).await;
    let bytes = model_bytes("v1");
    let hash = registry.put_artifact(&bytes).await.unwrap();
    assert_eq!(hash, ContentHash::of(&bytes));
    let path = dir.path().join(artifact_location(&hash));
    let hex = hash.to_string();
    assert!(
        path.ends_with(format!("artifacts/{}/{hex}.vtpm", &hex[..2])),
        "{path:?}"
    );
    // The same bytes again (and as a second version) share one file.
    registry.put_artifact(&bytes).await.unwrap();
    let files: Vec<_> = std::fs::read_dir(path.parent().unwrap()).unwrap().collect();
    assert_eq!(files.len(), 1, "no temporary file is left either");
    assert_eq!(registry.read_artifact(&hash).await.unwrap(), bytes);

    // Chunks reassemble to the artifact.
    let mut reassembled = Vec::new();
    loop {
        let chunk = registry
            .artifact_chunk(&hash, reassembled.len() as u64, 7)
            .await
            .unwrap();
        assert_eq!(chunk.total, bytes.len() as u64);
        if chunk.bytes.is_empty() {
            break;
        }
        reassembled.extend_from_slice(&chunk.bytes);
    }
    assert_eq!(reassembled, bytes);
    assert!(matches!(
        registry
            .artifact_chunk(&hash, bytes.len() as u64 + 1, 7)
            .await,
        Err(RegistryError::OffsetPastEnd { .. })
    ));

    // The registry's signature over the hash verifies with its public key.
    let signed = registry.signed_artifact_hash(&hash).await.unwrap();
    crate::trust::verify_artifact(&registry.public_key(), &signed, &bytes).unwrap();

    // A damaged file is reported, never served.
    let mut damaged = bytes.clone();
    damaged[10] ^= 0x01;
    std::fs::write(&path, &damaged).unwrap();
    let error = registry.read_artifact(&hash).await.unwrap_err();
    assert!(
        matches!(error, RegistryError::CorruptArtifact { .. }),
        "{error:?}"
    );
    assert!(
        error.to_string().contains("is corrupt: its bytes hash to"),
        "{error}"
    );
    assert!(matches!(
        registry.artifact_chunk(&hash, 0, 7).await,
        Err(RegistryError::CorruptArtifact { .. })
    ));
    std::fs::write(&path, &bytes[..5]).unwrap();
    let error = registry.read_artifact(&hash).await.unwrap_err();
    assert!(error.to_string().contains("the file is 5 bytes"), "{error}");
    // A file cut short after a good check (the transfers of one rollout
    // rely on it for VERIFIED_FOR) is refused at any chunk.
    registry.put_artifact(&bytes).await.unwrap();
    registry.artifact_chunk(&hash, 0, 7).await.unwrap();
    std::fs::write(&path, &bytes[..5]).unwrap();
    for offset in [0, 7] {
        let error = registry.artifact_chunk(&hash, offset, 7).await.unwrap_err();
        assert!(error.to_string().contains("the file is 5 bytes"), "{error}");
    }
    // Storing the bytes again repairs the file.
    registry.put_artifact(&bytes).await.unwrap();
    assert_eq!(registry.read_artifact(&hash).await.unwrap(), bytes);
    std::fs::remove_file(&path).unwrap();
    let error = registry.read_artifact(&hash).await.unwrap_err();
    assert!(error.to_string().contains("missing"), "{error}");
    assert!(matches!(
        registry.read_artifact(&ContentHash([0; 32])).await,
        Err(RegistryError::NoSuchArtifact { .. })
    ));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_key_is_made_once_private_and_kept() {
    let dir = tempfile::tempdir().unwrap();
    let registry = Registry::open(dir.path()).await.unwrap();
    let public = registry.public_key();
    registry.close().await;
    let key_file = dir.path().join(KEY_FILE);
    let mode = std::fs::metadata(&key_file).unwrap().permissions().mode();
    assert_eq!(mode & 0o777, 0o600);
    let reopened = Registry::open(dir.path()).await.unwrap();
    assert_eq!(reopened.public_key(), public);
    reopened.close().await;

    std::fs::set_permissions(&key_file, std::fs::Permissions::from_mode(0o644)).unwrap();
    let error = Registry::open(dir.path()).await.unwrap_err();
    assert!(error.to_string().contains("readable by others"), "{error}");
    std::fs::set_permissions(&key_file, std::fs::Permissions::from_mode(0o600)).unwrap();
    std::fs::write(&key_file, [1u8; 5]).unwrap();
    let error = Registry::open(dir.path()).await.unwrap_err();
    assert!(error.to_string().contains("is 5 bytes"), "{error}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_audit_history_is_append_only() {
    let dir = tempfile::tempdir().unwrap();
    let registry = registry_with(&dir, 1, &["cell-a"]).await;
    for statement in ["UPDATE audit SET actor = 'mallory'", "DELETE FROM audit"] {
        let error = sqlx::query(statement)
            .execute(registry.pool())
            .await
            .unwrap_err();
        assert!(error.to_string().contains("append-only"), "{error}");
    }
    let audit = registry.audit_entries(0, 100).await.unwrap();
    assert!(audit.iter().all(|entry| entry.actor != "mallory"));
    assert!(
        audit
            .iter()
            .any(|entry| entry.action == "cell.online" && entry.subject == "cell-a")
    );
    // Paging.
    let first = registry.audit_entries(0, 1).await.unwrap();
    let rest = registry.audit_entries(first[0].id, 100).await.unwrap();
    assert_eq!(first.len() + rest.len(), audit.len());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_finished_upload_is_moved_into_the_store_not_copied() {
    use crate::uploads::{Progress, UPLOADS_DIR, Uploads};
    use std::os::unix::fs::MetadataExt;
    let dir = tempfile::tempdir().unwrap();
    let registry = Registry::open(dir.path()).await.unwrap();
    let (mut uploads, _) = Uploads::open(dir.path()).unwrap();
    let bytes = model_bytes("staged");
    let hash = ContentHash::of(&bytes);
    let total = bytes.len() as u64;
    let now = std::time::Instant::now();
    let half = bytes.len() / 2;
    uploads
        .chunk("ada", hash, total, 0, &bytes[..half], now)
        .unwrap();
    let Progress::Complete(staged) = uploads
        .chunk("ada", hash, total, half as u64, &bytes[half..], now)
        .unwrap()
    else {
        panic!("not complete");
    };
    let inode = std::fs::metadata(staged.path()).unwrap().ino();
    assert_eq!(registry.put_staged_artifact(staged).await.unwrap(), hash);
    // The same file, renamed: its inode is the staging file's.
    let stored = dir.path().join(artifact_location(&hash));
    assert_eq!(std::fs::metadata(&stored).unwrap().ino(), inode);
    assert_eq!(
        std::fs::read_dir(dir.path().join(UPLOADS_DIR))
            .unwrap()
            .count(),
        0
    );
    // Recorded with its size (read_artifact checks it) and signed.
    assert_eq!(registry.read_artifact(&hash).await.unwrap(), bytes);
    registry.signed_artifact_hash(&hash).await.unwrap();
}
