//! The security review's flood against the real service on loopback:
//! several partial uploads announcing large artifacts. Their bytes must
//! live in staging files, not in the registry's memory (the service runs
//! in this process, so this process's resident set is the registry's), and
//! one uploader's flood past its quota is refused while an honest artifact
//! still goes through. Staging files a crash left are gone at start.
//!
//! Alone in its test binary, so no other test's allocations move the
//! resident-set figures.

use std::path::Path;
use tokio_util::sync::CancellationToken;
use vtp_bus::{BusConfig, free_loopback_endpoint};
use vtp_proto::keys::Keys;
use vtp_proto::registry::{MAX_ARTIFACT_CHUNK, RegistryRequest, RegistryResponse};
use vtp_proto::{ContentHash, ImageSize};
use vtp_registry::client::{ClientError, RegistryClient};
use vtp_registry::service::{
    MAX_UPLOAD_BYTES_PER_IDENTITY, MAX_UPLOADS, RegistryConfig, RegistryService,
};
use vtp_registry::uploads::UPLOADS_DIR;

/// Uploads in the flood (fewer than [`MAX_UPLOADS`], so the refusal below
/// is the quota's, not the count's).
const FLOOD_UPLOADS: u64 = 3;
/// What each flooding upload announces: together 900 MiB of the 1 GiB
/// quota.
const FLOOD_TOTAL: u64 = 300 << 20;
/// Chunks each flooding upload sends: 64 MiB each, 192 MiB in all.
const FLOOD_CHUNKS: u64 = 16;
/// Most the resident set may grow while 192 MiB are staged. Before the
/// uploads were staged on disk the growth was at least the bytes held;
/// what may grow now is the allocator keeping a few freed 4 MiB request
/// buffers (client, Zenoh, decode).
const RSS_GROWTH_BOUND: u64 = 64 << 20;

// The flood fits the quota and the count; one more upload does not fit
// the quota.
const _: () = assert!(FLOOD_UPLOADS < MAX_UPLOADS as u64);
const _: () = assert!(FLOOD_UPLOADS * FLOOD_TOTAL <= MAX_UPLOAD_BYTES_PER_IDENTITY);
const _: () = assert!((FLOOD_UPLOADS + 1) * FLOOD_TOTAL > MAX_UPLOAD_BYTES_PER_IDENTITY);

fn resident_bytes() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let line = status
        .lines()
        .find(|line| line.starts_with("VmRSS:"))
        .expect("a VmRSS line");
    let kib: u64 = line
        .trim_start_matches("VmRSS:")
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .unwrap();
    kib << 10
}

/// (files, bytes) in the staging directory.
fn staged_on_disk(data: &Path) -> (u64, u64) {
    std::fs::read_dir(data.join(UPLOADS_DIR))
        .unwrap()
        .map(|entry| entry.unwrap().metadata().unwrap().len())
        .fold((0, 0), |(files, bytes), len| (files + 1, bytes + len))
}

/// A tiny valid model.
fn small_model() -> Vec<u8> {
    vtp_proto::fixture::small_model(
        ImageSize {
            width: 2,
            height: 1,
        },
        "flood",
    )
    .encode()
}

async fn send_chunk(
    client: &RegistryClient,
    hash: ContentHash,
    total: u64,
    offset: u64,
) -> Result<RegistryResponse, ClientError> {
    client
        .request(&RegistryRequest::UploadArtifact {
            hash,
            total,
            offset,
            bytes: vec![offset as u8; MAX_ARTIFACT_CHUNK as usize],
        })
        .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flood_of_partial_uploads_is_staged_on_disk_and_refused_past_the_quota() {
    let keys = Keys::new("t-upload-flood".parse().unwrap());
    let endpoint = free_loopback_endpoint().unwrap();
    let data = tempfile::tempdir().unwrap();
    let bus = |config: BusConfig| config.with_namespace(keys.namespace().clone());
    let router = vtp_bus::open(&bus(BusConfig::router(&endpoint)))
        .await
        .unwrap();
    // What a crashed run left: deleted when the service starts.
    std::fs::create_dir_all(data.path().join(UPLOADS_DIR)).unwrap();
    std::fs::write(
        data.path().join(UPLOADS_DIR).join("left-by-a-crash.part"),
        vec![0u8; 1 << 20],
    )
    .unwrap();
    let shutdown = CancellationToken::new();
    let service = RegistryService::start(
        &RegistryConfig {
            data: data.path().to_owned(),
            keys: keys.clone(),
            authority: None,
            identity: None,
        },
        router.clone(),
        shutdown.clone(),
    )
    .await
    .unwrap();
    let sender = vtp_bus::open(&bus(BusConfig::client(&endpoint)))
        .await
        .unwrap();
    let client = RegistryClient::new(sender, keys.clone());
    assert_eq!(staged_on_disk(data.path()), (0, 0));

    let chunk = u64::from(MAX_ARTIFACT_CHUNK);
    let hash = |n: u64| ContentHash([n as u8 + 1; 32]);
    // The first chunk of each warms up the session's and the allocator's
    // buffers before the resident set is read.
    for n in 0..FLOOD_UPLOADS {
        let answer = send_chunk(&client, hash(n), FLOOD_TOTAL, 0).await.unwrap();
        assert_eq!(
            answer,
            RegistryResponse::Uploaded {
                hash: hash(n),
                received: chunk
            }
        );
    }
    let before = resident_bytes();
    for k in 1..FLOOD_CHUNKS {
        for n in 0..FLOOD_UPLOADS {
            let answer = send_chunk(&client, hash(n), FLOOD_TOTAL, k * chunk)
                .await
                .unwrap();
            assert_eq!(
                answer,
                RegistryResponse::Uploaded {
                    hash: hash(n),
                    received: (k + 1) * chunk
                }
            );
        }
    }
    let after = resident_bytes();
    let staged = FLOOD_UPLOADS * FLOOD_CHUNKS * chunk;
    assert_eq!(staged_on_disk(data.path()), (FLOOD_UPLOADS, staged));
    let growth = after.saturating_sub(before);
    println!(
        "staged {} MiB in {FLOOD_UPLOADS} files; resident set {} -> {} MiB (+{} MiB, bound {} MiB)",
        staged >> 20,
        before >> 20,
        after >> 20,
        growth >> 20,
        RSS_GROWTH_BOUND >> 20
    );
    assert!(
        growth < RSS_GROWTH_BOUND,
        "the resident set grew by {growth} bytes while {staged} were staged"
    );

    // One more from the same (unauthenticated) uploader passes the quota:
    // refused, naming the limit, and nothing staged for it.
    let refused = send_chunk(&client, hash(FLOOD_UPLOADS), FLOOD_TOTAL, 0)
        .await
        .unwrap_err();
    let ClientError::Refused(reason) = &refused else {
        panic!("not a refusal: {refused}");
    };
    assert!(
        reason.contains(&MAX_UPLOAD_BYTES_PER_IDENTITY.to_string()),
        "{reason}"
    );
    assert_eq!(staged_on_disk(data.path()), (FLOOD_UPLOADS, staged));

    // The flood does not lock out an honest artifact that fits: it is
    // stored (moved from its staging file into the store) and reads back.
    let model = small_model();
    let stored = client.upload_artifact(&model, |_, _| {}).await.unwrap();
    assert_eq!(stored, ContentHash::of(&model));
    assert_eq!(
        service.registry().read_artifact(&stored).await.unwrap(),
        model
    );
    assert_eq!(staged_on_disk(data.path()), (FLOOD_UPLOADS, staged));
    // Bytes that are not a model are refused and their file removed.
    let junk = vec![9u8; 1000];
    let refused = client.upload_artifact(&junk, |_, _| {}).await.unwrap_err();
    assert!(matches!(refused, ClientError::Refused(_)), "{refused}");
    assert_eq!(staged_on_disk(data.path()), (FLOOD_UPLOADS, staged));

    // Stopping the service deletes what was staged.
    shutdown.cancel();
    service.stopped().await.unwrap();
    assert_eq!(staged_on_disk(data.path()), (0, 0));
}
