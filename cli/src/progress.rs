//! Progress a person can follow wherever stderr goes: bars on a terminal
//! (indicatif), and on a pipe or a file plain lines without escape codes:
//! one when what is being done changes, otherwise at most one every
//! [`PLAIN_LINE_EVERY`], and one when it ends. `--json` runs are quiet.

use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use std::io::IsTerminal;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Most often a plain line repeats what is being done with new numbers.
pub const PLAIN_LINE_EVERY: Duration = Duration::from_secs(5);

/// Where a command's progress goes; made once per command.
#[derive(Clone)]
pub enum Bars {
    /// Bars on a terminal.
    Terminal(MultiProgress),
    /// Plain lines on stderr.
    Plain,
    /// Nothing (`--json`).
    Quiet,
}

impl Bars {
    /// Bars on a terminal, plain lines otherwise; nothing if `quiet`.
    pub fn new(quiet: bool) -> Bars {
        if quiet {
            Bars::Quiet
        } else if std::io::stderr().is_terminal() {
            Bars::Terminal(MultiProgress::new())
        } else {
            Bars::Plain
        }
    }

    /// A bar of `length` steps named `label`.
    pub fn bar(&self, label: &str, length: u64) -> Progress {
        self.make(label, Some(length))
    }

    /// A spinner named `label` (no known length).
    pub fn spinner(&self, label: &str) -> Progress {
        self.make(label, None)
    }

    fn make(&self, label: &str, length: Option<u64>) -> Progress {
        let bar = match self {
            Bars::Terminal(multi) => {
                let bar = match length {
                    Some(length) => multi.add(ProgressBar::new(length)).with_style(
                        ProgressStyle::with_template("{prefix:>12} [{bar:30}] {percent:>3}% {msg}")
                            .expect("a valid template")
                            .progress_chars("=> "),
                    ),
                    None => {
                        let bar = multi.add(ProgressBar::new_spinner());
                        bar.enable_steady_tick(Duration::from_millis(100));
                        bar
                    }
                };
                bar.set_prefix(label.to_owned());
                Some(bar)
            }
            Bars::Plain | Bars::Quiet => None,
        };
        Progress {
            bar,
            plain: matches!(self, Bars::Plain).then(|| {
                Arc::new(Mutex::new(Plain {
                    label: label.to_owned(),
                    length,
                    ..Plain::default()
                }))
            }),
        }
    }
}

/// One bar (or its plain lines). Cheap to clone.
#[derive(Clone)]
pub struct Progress {
    bar: Option<ProgressBar>,
    plain: Option<Arc<Mutex<Plain>>>,
}

#[derive(Default)]
struct Plain {
    label: String,
    length: Option<u64>,
    position: u64,
    message: String,
    /// What the last line said, its numbers left out.
    last_shape: Option<String>,
    last_line: Option<Instant>,
}

impl Plain {
    fn line(&self, message: &str) -> String {
        match self.length {
            Some(length) if length > 0 => format!(
                "{}: {:>3} % {message}",
                self.label,
                (100 * self.position.min(length)) / length
            ),
            _ => format!("{}: {message}", self.label),
        }
    }
}

/// `text` with its digits left out: two messages of one shape say the
/// same thing with new numbers.
fn shape(text: &str) -> String {
    text.chars().filter(|c| !c.is_ascii_digit()).collect()
}

impl Progress {
    pub fn set_length(&self, length: u64) {
        if let Some(bar) = &self.bar {
            bar.set_length(length);
        }
        if let Some(plain) = &self.plain {
            plain.lock().unwrap_or_else(|e| e.into_inner()).length = Some(length);
        }
    }

    pub fn set_position(&self, position: u64) {
        if let Some(bar) = &self.bar {
            bar.set_position(position);
        }
        if let Some(plain) = &self.plain {
            plain.lock().unwrap_or_else(|e| e.into_inner()).position = position;
        }
    }

    pub fn inc(&self, steps: u64) {
        if let Some(bar) = &self.bar {
            bar.inc(steps);
        }
        if let Some(plain) = &self.plain {
            plain.lock().unwrap_or_else(|e| e.into_inner()).position += steps;
        }
    }

    /// What is being done: on a pipe, a line at once if it is something
    /// else than before, else at most every [`PLAIN_LINE_EVERY`].
    pub fn set_message(&self, message: impl Into<String>) {
        let message = message.into();
        if let Some(plain) = &self.plain {
            let mut plain = plain.lock().unwrap_or_else(|e| e.into_inner());
            let new_shape = shape(&message);
            let due = plain.last_shape.as_deref() != Some(new_shape.as_str())
                || plain
                    .last_line
                    .is_none_or(|last| last.elapsed() >= PLAIN_LINE_EVERY);
            if due && message != plain.message {
                eprintln!("{}", plain.line(&message));
                plain.last_shape = Some(new_shape);
                plain.last_line = Some(Instant::now());
            }
            plain.message = message.clone();
        }
        if let Some(bar) = &self.bar {
            bar.set_message(message);
        }
    }

    /// Ends the bar with `message`, which stays on screen (a line on a
    /// pipe).
    pub fn finish_with_message(&self, message: impl Into<String>) {
        let message = message.into();
        if let Some(plain) = &self.plain {
            let mut plain = plain.lock().unwrap_or_else(|e| e.into_inner());
            if let Some(length) = plain.length {
                plain.position = length;
            }
            eprintln!("{}", plain.line(&message));
        }
        if let Some(bar) = &self.bar {
            bar.finish_with_message(message);
        }
    }

    /// Prints a line of its own on stderr without breaking the bar; also
    /// when quiet (`--json` keeps stdout for JSON, and a note is news, not
    /// progress).
    pub fn note(&self, line: &str) {
        match &self.bar {
            Some(bar) => bar.suspend(|| eprintln!("{line}")),
            None => eprintln!("{line}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_of_one_shape_differ_only_in_their_numbers() {
        assert_eq!(
            shape("training the network, epoch 12, residual 1.5e-3"),
            shape("training the network, epoch 130, residual 9.1e-4")
        );
        assert_ne!(
            shape("principal components"),
            shape("training the network, epoch 1")
        );
    }

    #[test]
    fn a_plain_line_says_the_label_percent_and_message() {
        let plain = Plain {
            label: "job 3".into(),
            length: Some(1000),
            position: 455,
            ..Plain::default()
        };
        assert_eq!(
            plain.line("training the network"),
            "job 3:  45 % training the network"
        );
        let spinner = Plain {
            label: "streaming".into(),
            ..Plain::default()
        };
        assert_eq!(
            spinner.line("1 of 2 complete"),
            "streaming: 1 of 2 complete"
        );
    }
}
