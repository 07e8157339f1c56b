use super::*;
use crate::wire::{WireError, decode, encode};

fn cell() -> CellId {
    "cell-1".parse().unwrap()
}

fn task() -> TaskId {
    "push".parse().unwrap()
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

// Golden bytes: a change here is a wire-format change and needs a version
// bump of the message type. The expected values were computed outside
// Rust (postcard: varint integers, f32/f64 little-endian, enum variant
// index as varint, Option as 0/1, length-prefixed strings and sequences).

/// "cell-1", "push".
const CELL_TASK: &str = concat!("0663656c6c2d31", "0470757368");
/// The paper's training parameters: lr 0.05, momentum 0.9, batch 32,
/// 5000 epochs, 300 s, tolerance 0.01, patience 25.
const PAPER_TRAINING: &str = concat!(
    "cdcc4c3d", "6666663f", "20", "8827", "00009643", "0ad7233c", "19"
);

#[test]
fn paper_spec_golden_bytes() {
    let spec = JobSpec::paper(cell(), task());
    let bytes = encode(&spec);
    assert_eq!(
        hex(&bytes),
        format!(
            "564a53500100{CELL_TASK}{}{}{}{PAPER_TRAINING}{}",
            "00",   // all complete episodes
            "00",   // no lighting measure
            "3232", // N 50, 50 hidden
            "01"    // seed
        )
    );
    assert_eq!(decode::<JobSpec>(&bytes).unwrap(), spec);
}

#[test]
fn request_golden_bytes() {
    let spec = JobSpec {
        episodes: Some(vec![3, 300]),
        lighting: LightingMeasure::Diversify {
            gammas: vec![0.8, 1.2],
        },
        ..JobSpec::paper(cell(), task())
    };
    let submit = JobRequest::Submit {
        spec,
        requested_by: "ada".into(),
    };
    let bytes = encode(&submit);
    assert_eq!(
        hex(&bytes),
        format!(
            "564a52510200{}{CELL_TASK}{}{}{}{PAPER_TRAINING}{}{}",
            "00",                   // Submit
            "010203ac02",           // Some([3, 300])
            "0202cdcc4c3f9a99993f", // Diversify [0.8, 1.2]
            "3232",                 // N, hidden
            "01",                   // seed
            "03616461"              // "ada"
        )
    );
    assert_eq!(decode::<JobRequest>(&bytes).unwrap(), submit);

    let others = [
        (
            JobRequest::Status(JobId(7)),
            "564a52510200".to_owned() + "01" + "07",
        ),
        (
            JobRequest::Cancel {
                job: JobId(7),
                requested_by: "bob".into(),
            },
            "564a5251020002".to_owned() + "07" + "03626f62",
        ),
        (
            JobRequest::List {
                cell: Some(cell()),
                include_finished: true,
            },
            "564a5251020003".to_owned() + "01" + "0663656c6c2d31" + "01",
        ),
        (
            JobRequest::Episodes {
                cell: None,
                limit: 300,
            },
            "564a5251020005".to_owned() + "00" + "ac02",
        ),
    ];
    for (request, expected) in others {
        let bytes = encode(&request);
        assert_eq!(hex(&bytes), expected, "{request:?}");
        assert_eq!(decode::<JobRequest>(&bytes).unwrap(), request);
    }
}

fn succeeded_status() -> JobStatus {
    JobStatus {
        id: JobId(12),
        spec: JobSpec::paper(cell(), task()),
        state: JobState::Succeeded,
        submitted_by: "ada".into(),
        submitted_unix_ms: 1_700_000_000_000,
        started_unix_ms: Some(1_700_000_001_000),
        finished_unix_ms: Some(1_700_000_003_000),
        attempts: 1,
        cancel_requested_by: None,
        error: None,
        result: Some(JobResult {
            model_hash: ContentHash([7; 32]),
            model_bytes: 1000,
            model_path: "models/job-12.vtpm".into(),
            episodes: vec![1, 2],
            frames: 817,
            training_images: 817,
            pca_seconds: 1.0,
            bpm_seconds: 2.0,
            epochs: 100,
            final_residual: 0.5,
            stop_reason: StopReason::Converged,
        }),
        progress: None,
        publication: Some(Publication::Registered(ModelVersion::new(
            "push".parse().unwrap(),
            1,
        ))),
    }
}

#[test]
fn response_golden_bytes() {
    let status = JobResponse::Status(Box::new(succeeded_status()));
    let bytes = encode(&status);
    let result = format!(
        "{}{}{}{}{}{}{}{}{}{}{}",
        "07".repeat(32),                          // hash
        "e807",                                   // 1000 bytes
        "126d6f64656c732f6a6f622d31322e7674706d", // path
        "020102",                                 // episodes [1, 2]
        "b106",                                   // 817 frames
        "b106",                                   // 817 images
        "000000000000f03f",                       // PCA 1 s
        "0000000000000040",                       // BPM 2 s
        "64",                                     // 100 epochs
        "0000003f",                               // residual 0.5
        "00"                                      // converged
    );
    assert_eq!(
        hex(&bytes),
        format!(
            "564a52530400{}{}{CELL_TASK}{}{PAPER_TRAINING}{}{}{}{}{}{}{}{}{}{result}{}{}",
            "01",               // Status
            "0c",               // job 12
            "00003232",         // all episodes, no lighting, N, hidden
            "01",               // seed
            "02",               // succeeded
            "03616461",         // "ada"
            "80d095ffbc31",     // submitted
            "01e8d795ffbc31",   // started
            "01b8e795ffbc31",   // finished
            "01",               // attempts
            "0000",             // no cancel request, no error
            "01",               // Some(result)
            "00",               // no progress
            "0101047075736801"  // Some(Registered(push@1))
        )
    );
    assert_eq!(decode::<JobResponse>(&bytes).unwrap(), status);

    // The other publication states, in place of the last bytes above.
    let registered_len = "0101047075736801".len();
    let before_publication = &hex(&bytes)[..hex(&bytes).len() - registered_len];
    let publications = [
        (None, "00".to_owned()),
        (
            Some(Publication::Pending {
                attempts: 2,
                last_error: Some("no".into()),
            }),
            "010002".to_owned() + "01026e6f",
        ),
        (
            Some(Publication::Refused {
                attempts: 3,
                reason: "no".into(),
            }),
            "010203".to_owned() + "026e6f",
        ),
    ];
    for (publication, expected) in publications {
        let mut status = succeeded_status();
        status.publication = publication;
        let response = JobResponse::Status(Box::new(status));
        let bytes = encode(&response);
        assert_eq!(hex(&bytes), format!("{before_publication}{expected}"));
        assert_eq!(decode::<JobResponse>(&bytes).unwrap(), response);
    }

    let others = [
        (JobResponse::Submitted(JobId(12)), "564a52530400000c"),
        (JobResponse::Cancelled(JobId(12)), "564a52530400020c"),
        (
            JobResponse::List(vec![]),
            concat!("564a52530400", "03", "00"),
        ),
        (
            JobResponse::Refused("no".into()),
            concat!("564a52530400", "04", "026e6f"),
        ),
        (
            JobResponse::Episodes(vec![EpisodeSummary {
                cell: cell(),
                episode: 3,
                task: Some(task()),
                operator: Some("ada".into()),
                started_unix_ms: Some(1_700_000_000_000),
                steps: 300,
                duration_ms: None,
                arrival: EpisodeArrival::CellOffline,
                kind: EpisodeClass::Retake,
                corrects: Some("push@3 (no progress), taught again from its start".into()),
            }]),
            concat!(
                "564a52530400",
                "06",                 // Episodes
                "01",                 // one
                "0663656c6c2d31",     // cell-1
                "03",                 // episode 3
                "010470757368",       // Some(push)
                "0103616461",         // Some("ada")
                "0180d095ffbc31",     // started
                "ac02",               // 300 steps
                "00",                 // no duration yet
                "02",                 // cell offline
                "02",                 // a retake
                "01",                 // Some(what it corrects)
                "31",                 // 49 bytes
                "7075736840332028",   // "push@3 ("
                "6e6f2070726f677265", // "no progre"
                "7373292c2074617567", // "ss), taug"
                "687420616761696e20", // "ht again "
                "66726f6d2069747320", // "from its "
                "7374617274"          // "start"
            ),
        ),
    ];
    for (response, expected) in others {
        let bytes = encode(&response);
        assert_eq!(hex(&bytes), expected, "{response:?}");
        assert_eq!(decode::<JobResponse>(&bytes).unwrap(), response);
    }
}

#[test]
fn progress_golden_bytes() {
    let progress = JobProgress {
        job: JobId(12),
        cell: cell(),
        task: task(),
        phase: JobPhase::Bpm,
        fraction: 0.5,
        pca_seconds: Some(1.5),
        epoch: Some(40),
        residual: Some(0.25),
        eta_seconds: Some(2.0),
        message: None,
    };
    let bytes = encode(&progress);
    assert_eq!(
        hex(&bytes),
        format!(
            "564a50470100{}{CELL_TASK}{}{}{}{}{}{}{}",
            "0c",                 // job 12
            "03",                 // Bpm
            "0000003f",           // 0.5
            "01000000000000f83f", // PCA 1.5 s
            "0128",               // epoch 40
            "010000803e",         // residual 0.25
            "010000000000000040", // ETA 2 s
            "00"                  // no message
        )
    );
    assert_eq!(decode::<JobProgress>(&bytes).unwrap(), progress);
}

#[test]
fn job_result_round_trips_through_its_own_tag() {
    let result = succeeded_status().result.unwrap();
    let bytes = encode(&result);
    assert_eq!(&bytes[..4], b"VJRE");
    assert_eq!(decode::<JobResult>(&bytes).unwrap(), result);
}

#[test]
fn a_future_version_is_named_for_every_job_message() {
    fn future<M: WireMessage + std::fmt::Debug>(message: &M) {
        let mut bytes = encode(message);
        bytes[4] = M::VERSION as u8 + 1;
        assert_eq!(
            decode::<M>(&bytes).unwrap_err(),
            WireError::FutureVersion {
                found: M::VERSION + 1,
                supported: M::VERSION
            }
        );
    }
    let status = succeeded_status();
    future(&JobRequest::Status(JobId(1)));
    future(&JobResponse::Status(Box::new(status.clone())));
    future(&status.spec);
    future(&status.result.clone().unwrap());
    future(&JobProgress {
        job: JobId(1),
        cell: cell(),
        task: task(),
        phase: JobPhase::Loading,
        fraction: 0.0,
        pca_seconds: None,
        epoch: None,
        residual: None,
        eta_seconds: None,
        message: Some("loading".into()),
    });
    // And one message type is not read as another.
    assert!(matches!(
        decode::<JobResponse>(&encode(&JobRequest::Status(JobId(1)))),
        Err(WireError::WrongTag { .. })
    ));
}

#[test]
fn paper_spec_is_the_paper_and_valid() {
    let spec = JobSpec::paper(cell(), task());
    spec.validate().unwrap();
    let bpm = spec.bpm_params();
    assert_eq!(bpm, BpmParams::default());
    assert_eq!((spec.components, bpm.hidden), (50, 50));
    assert_eq!((bpm.momentum, bpm.time_budget_s), (0.9, 300.0));
}

#[test]
fn validation_names_what_is_wrong() {
    let paper = JobSpec::paper(cell(), task());
    let cases: Vec<(JobSpec, JobSpecError)> = vec![
        (
            JobSpec {
                episodes: Some(vec![]),
                ..paper.clone()
            },
            JobSpecError::NoEpisodes,
        ),
        (
            JobSpec {
                episodes: Some(vec![1, 2, 1]),
                ..paper.clone()
            },
            JobSpecError::DuplicateEpisode(1),
        ),
        (
            JobSpec {
                components: 0,
                ..paper.clone()
            },
            JobSpecError::NoComponents,
        ),
        (
            JobSpec {
                hidden: 0,
                ..paper.clone()
            },
            JobSpecError::NoHiddenUnits,
        ),
        (
            JobSpec {
                lighting: LightingMeasure::Diversify {
                    gammas: vec![0.8, -1.0],
                },
                ..paper.clone()
            },
            JobSpecError::BadGamma(-1.0),
        ),
        (
            JobSpec {
                training: TrainingParams {
                    momentum: 1.0,
                    ..TrainingParams::default()
                },
                ..paper.clone()
            },
            JobSpecError::Training("momentum must be in [0, 1)"),
        ),
        (
            JobSpec {
                training: TrainingParams {
                    time_budget_s: f32::NAN,
                    ..TrainingParams::default()
                },
                ..paper.clone()
            },
            JobSpecError::Training("time_budget_s must be positive"),
        ),
    ];
    for (spec, expected) in cases {
        assert_eq!(spec.validate(), Err(expected));
    }
}

#[test]
fn job_states_have_stable_names() {
    for state in JobState::ALL {
        assert_eq!(state.as_str().parse::<JobState>().unwrap(), state);
    }
    assert_eq!(
        JobState::ALL.map(JobState::is_finished),
        [false, false, true, true, true]
    );
    assert!("done".parse::<JobState>().is_err());
    assert_eq!(JobId(4).to_string(), "job 4");
}

#[test]
fn an_answer_names_its_kind_in_words() {
    assert_eq!(JobResponse::Submitted(JobId(1)).kind(), "a submitted job");
    assert_eq!(JobResponse::Episodes(vec![]).kind(), "episodes");
}
