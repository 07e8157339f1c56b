use super::*;
use vtp_proto::ImageSize;

fn start(episode: u64) -> EpisodeStart {
    EpisodeStart {
        cell: "cell-1".parse().unwrap(),
        task: "push".parse().unwrap(),
        episode,
        image: ImageSize {
            width: 8,
            height: 4,
        },
        operator: "test".into(),
        started_unix_ms: 0,
        kind: vtp_proto::episode::EpisodeKind::Demonstration,
    }
}

fn step(sequence: u64) -> Step {
    Step {
        sequence,
        capture_ns: sequence * 33_333_333,
        frame: (0..32).map(|i| (i as u64 + sequence) as u8).collect(),
        movement_mm: [sequence as f32 * 0.1, -0.2],
        hand_mm: [300.0 + sequence as f32, 0.0, 24.0],
    }
}

fn cell() -> CellId {
    "cell-1".parse().unwrap()
}

#[test]
fn a_finished_episode_reads_back_whole() {
    let directory = tempfile::tempdir().unwrap();
    let spool = Spool::open(directory.path()).unwrap();
    let mut writer = spool.begin(start(0)).unwrap();
    for sequence in 0..10 {
        writer.append(&step(sequence)).unwrap();
    }
    let summary = writer.finish().unwrap();
    assert_eq!((summary.steps, summary.complete), (10, true));
    let reader = spool.read(&cell(), 0).unwrap();
    assert!(reader.complete);
    assert_eq!(reader.end.as_ref().unwrap().steps, 10);
    assert_eq!(reader.torn_bytes, 0);
    assert_eq!(reader.step(5).unwrap(), step(5));
    assert!(matches!(
        reader.step(10),
        Err(SpoolError::NoSuchStep {
            sequence: 10,
            steps: 10
        })
    ));
    assert_eq!(spool.episodes().unwrap(), vec![summary]);
    assert_eq!(spool.next_episode(&cell()).unwrap(), 1);
}

#[test]
fn an_unfinished_episode_is_incomplete_not_lost() {
    let directory = tempfile::tempdir().unwrap();
    let spool = Spool::open(directory.path()).unwrap();
    let mut writer = spool.begin(start(3)).unwrap();
    for sequence in 0..6 {
        writer.append(&step(sequence)).unwrap();
    }
    drop(writer); // as if the process died without finishing
    let reader = spool.scan(&cell(), 3).unwrap();
    assert!(!reader.complete && reader.end.is_none());
    assert_eq!(reader.steps(), 6);
    assert_eq!(reader.step(5).unwrap(), step(5));
}

#[test]
fn a_torn_or_corrupt_tail_keeps_everything_before_it() {
    let directory = tempfile::tempdir().unwrap();
    let spool = Spool::open(directory.path()).unwrap();
    let mut writer = spool.begin(start(0)).unwrap();
    for sequence in 0..8 {
        writer.append(&step(sequence)).unwrap();
    }
    drop(writer);
    let records = directory.path().join("cell-1/00000000/records");
    // A write cut in the middle of a record.
    let partial = &Record::Step(step(8)).encode()[..40];
    OpenOptions::new()
        .append(true)
        .open(&records)
        .unwrap()
        .write_all(partial)
        .unwrap();
    let reader = spool.scan(&cell(), 0).unwrap();
    assert_eq!((reader.steps(), reader.torn_bytes), (8, 40));
    assert_eq!(reader.stop, Some(ScanStop::Cut { record: 9 }));

    // A flipped byte inside step 4: steps 0-3 stay readable.
    let mut bytes = fs::read(&records).unwrap();
    let step_len = Record::Step(step(0)).encode().len();
    let start_len = Record::Start(start(0)).encode().len();
    bytes[start_len + 4 * step_len + 30] ^= 0xff;
    fs::write(&records, &bytes).unwrap();
    let reader = spool.scan(&cell(), 0).unwrap();
    assert_eq!(reader.steps(), 4);
    assert_eq!(reader.step(3).unwrap(), step(3));
    assert_eq!(
        reader.stop,
        Some(ScanStop::Damaged {
            record: 5,
            error: RecordError::Checksum
        })
    );
}

#[test]
fn bad_steps_are_refused_and_episodes_are_never_overwritten() {
    let directory = tempfile::tempdir().unwrap();
    let spool = Spool::open(directory.path()).unwrap();
    let mut writer = spool.begin(start(0)).unwrap();
    assert!(matches!(
        writer.append(&step(1)),
        Err(SpoolError::Sequence {
            expected: 0,
            found: 1
        })
    ));
    let mut wrong = step(0);
    wrong.frame.pop();
    assert!(matches!(
        writer.append(&wrong),
        Err(SpoolError::FrameSize { .. })
    ));
    writer.append(&step(0)).unwrap();
    assert!(matches!(spool.begin(start(0)), Err(SpoolError::Exists(_))));
}

/// Writes through to a real file until `budget` bytes, then fails as a
/// full disk does.
struct FillsUp {
    file: File,
    budget: usize,
}

impl Write for FillsUp {
    fn write(&mut self, bytes: &[u8]) -> io::Result<usize> {
        if bytes.len() > self.budget {
            let fit = self.budget;
            self.file.write_all(&bytes[..fit])?;
            self.budget = 0;
            return Err(io::Error::from_raw_os_error(28));
        }
        self.budget -= bytes.len();
        self.file.write(bytes)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.file.flush()
    }
}

impl SpoolFile for FillsUp {
    fn sync(&mut self) -> io::Result<()> {
        self.file.sync_data()
    }
}

#[test]
fn a_full_disk_stops_recording_with_a_clear_error_and_keeps_the_rest() {
    let directory = tempfile::tempdir().unwrap();
    let episode_dir = directory.path().join("cell-1/00000000");
    fs::create_dir_all(&episode_dir).unwrap();
    let file = File::create(episode_dir.join("records")).unwrap();
    let step_len = Record::Step(step(0)).encode().len();
    let start_len = Record::Start(start(0)).encode().len();
    let budget = start_len + 5 * step_len + step_len / 2;
    let mut writer = EpisodeWriter::new(
        episode_dir.clone(),
        Box::new(FillsUp { file, budget }),
        start(0),
    )
    .unwrap();
    let mut appended = 0;
    let error = loop {
        match writer.append(&step(appended)) {
            Ok(()) => appended += 1,
            Err(error) => break error,
        }
    };
    assert_eq!(appended, 5);
    assert!(error.to_string().contains("disk is full"), "{error}");
    assert!(matches!(
        writer.append(&step(5)),
        Err(SpoolError::Broken(_))
    ));
    let reader = EpisodeReader::open(&episode_dir).unwrap();
    assert_eq!(reader.steps(), 5);
    assert!(!reader.complete);

    // The kernel's own full device says the same.
    let full = OpenOptions::new().write(true).open("/dev/full");
    if let Ok(full) = full {
        let result = EpisodeWriter::new(episode_dir, Box::new(full), start(0));
        let error = result.err().expect("/dev/full accepts nothing");
        assert!(error.to_string().contains("disk is full"), "{error}");
    }
}

/// A finished episode of `steps` steps at `directory`; its records file
/// and `COMPLETE` marker.
fn finished(directory: &Path, steps: u64) -> (PathBuf, PathBuf, PathBuf) {
    let spool = Spool::open(directory).unwrap();
    let mut writer = spool.begin(start(0)).unwrap();
    for sequence in 0..steps {
        writer.append(&step(sequence)).unwrap();
    }
    let episode = writer.finish().unwrap().path;
    (
        episode.join(RECORDS_FILE),
        episode.join(COMPLETE_MARKER),
        episode,
    )
}

#[test]
fn a_demonstration_is_read_whole_or_refused_saying_why() {
    let directory = tempfile::tempdir().unwrap();
    let (records, marker, episode) = finished(directory.path(), 6);
    let reader = EpisodeReader::open_complete(&episode).unwrap();
    assert_eq!(reader.steps(), 6);
    let original = fs::read(&records).unwrap();
    let start_len = Record::Start(start(0)).encode().len();
    let step_len = Record::Step(step(0)).encode().len();

    // A flipped byte in step 2's frame: record 3, damage, not a crash.
    let mut bytes = original.clone();
    bytes[start_len + 2 * step_len + 30] ^= 0x10;
    fs::write(&records, &bytes).unwrap();
    let error = EpisodeReader::open_complete(&episode).unwrap_err();
    assert!(
        matches!(error, SpoolError::Damaged { record: 3, steps: 2, ref reason, .. } if reason == "checksum"),
        "{error}"
    );
    let text = error.to_string();
    assert!(
        text.contains("record 3 is damaged (checksum); 2 steps readable"),
        "{text}"
    );
    // Spool::read is the same rule.
    assert!(
        Spool::open(directory.path())
            .unwrap()
            .read(&cell(), 0)
            .is_err()
    );

    // Half of the records cut off, the marker still there: damage too.
    fs::write(&records, &original[..original.len() / 2]).unwrap();
    let error = EpisodeReader::open_complete(&episode).unwrap_err();
    assert!(matches!(error, SpoolError::Damaged { .. }), "{error}");

    // Cut off and no marker: an interrupted episode.
    fs::remove_file(&marker).unwrap();
    let error = EpisodeReader::open_complete(&episode).unwrap_err();
    assert!(matches!(error, SpoolError::Incomplete { .. }), "{error}");
    assert!(error.to_string().contains("interrupted"), "{error}");

    // Whole records but no marker: stopped before the marker.
    fs::write(&records, &original).unwrap();
    let error = EpisodeReader::open_complete(&episode).unwrap_err();
    assert!(
        error.to_string().contains("never marked complete"),
        "{error}"
    );

    // Bytes after the End record.
    fs::write(&marker, b"6\n").unwrap();
    let mut longer = original.clone();
    longer.extend_from_slice(&Record::Step(step(6)).encode());
    fs::write(&records, &longer).unwrap();
    let error = EpisodeReader::open_complete(&episode).unwrap_err();
    assert!(
        matches!(error, SpoolError::Damaged { record: 8, .. }),
        "{error}"
    );
    fs::write(&records, &original).unwrap();
    assert_eq!(EpisodeReader::open_complete(&episode).unwrap().steps(), 6);
}

/// Every single-bit flip of a small spooled episode, in its records file
/// and in its `COMPLETE` marker, is refused by the reading rule, or it is
/// harmless: the episode reads back exactly as written.
///
/// None is harmless: every byte of the records file is covered by a
/// frame's magic, its length or its blake3 checksum (a flip in the length
/// makes the frame short, too long or its checksum wrong), and the
/// marker's text must be the step count. So the test also insists that
/// every flip is refused, and says how.
#[test]
fn every_bit_flip_of_a_spooled_episode_is_refused() {
    let directory = tempfile::tempdir().unwrap();
    let steps = 3;
    let (records, marker, episode) = finished(directory.path(), steps);
    let good_records = fs::read(&records).unwrap();
    let good_marker = fs::read(&marker).unwrap();
    let expected: Vec<Step> = (0..steps).map(step).collect();
    let mut refused = std::collections::BTreeMap::<&'static str, u64>::new();
    let mut harmless = Vec::new();
    for (file, good) in [(&records, &good_records), (&marker, &good_marker)] {
        for bit in 0..good.len() * 8 {
            let mut bytes = good.clone();
            bytes[bit / 8] ^= 1 << (bit % 8);
            fs::write(file, &bytes).unwrap();
            match EpisodeReader::open_complete(&episode) {
                Err(error) => {
                    let kind = match error {
                        SpoolError::Damaged { .. } => "damaged",
                        SpoolError::Incomplete { .. } => "incomplete",
                        SpoolError::BadMarker { .. } => "bad marker",
                        SpoolError::NotAnEpisode { .. } => "not an episode",
                        other => panic!("bit {bit} of {}: {other}", file.display()),
                    };
                    *refused.entry(kind).or_default() += 1;
                }
                Ok(reader) => {
                    let read = reader.all_steps().unwrap();
                    assert_eq!(
                        (read, reader.start.clone()),
                        (expected.clone(), start(0)),
                        "bit {bit} of {} was accepted and changed the episode",
                        file.display()
                    );
                    harmless.push((file.clone(), bit));
                }
            }
        }
        fs::write(file, good).unwrap();
    }
    let flips = (good_records.len() + good_marker.len()) as u64 * 8;
    eprintln!(
        "{flips} single-bit flips ({} bytes of records, {} of marker): {refused:?}",
        good_records.len(),
        good_marker.len()
    );
    assert_eq!(refused.values().sum::<u64>(), flips, "{refused:?}");
    assert!(harmless.is_empty(), "accepted unchanged: {harmless:?}");
    // The flips of the records' first frame make it not an episode; the
    // rest are damage (or, for the marker, a bad marker).
    assert!(
        refused["damaged"] > 0 && refused["bad marker"] > 0,
        "{refused:?}"
    );
    assert_eq!(
        EpisodeReader::open_complete(&episode).unwrap().steps(),
        steps
    );
}
