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
    let reader = spool.read(&cell(), 3).unwrap();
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
    let reader = spool.read(&cell(), 0).unwrap();
    assert_eq!((reader.steps(), reader.torn_bytes), (8, 40));

    // A flipped byte inside step 4: steps 0-3 stay readable.
    let mut bytes = fs::read(&records).unwrap();
    let step_len = Record::Step(step(0)).encode().len();
    let start_len = Record::Start(start(0)).encode().len();
    bytes[start_len + 4 * step_len + 30] ^= 0xff;
    fs::write(&records, &bytes).unwrap();
    let reader = spool.read(&cell(), 0).unwrap();
    assert_eq!(reader.steps(), 4);
    assert_eq!(reader.step(3).unwrap(), step(3));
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
