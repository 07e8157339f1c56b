//! Two cores or one for work split in halves: timed, not assumed.
//!
//! Handing half of a piece of work to another core costs its inputs' and
//! results' cache lines crossing between the cores, and waking that core;
//! a machine whose cores share little cache (or whose idle cores sleep
//! deep) can pay more for it than the half saves. Measured on two 2-core
//! VMs: one (Intel, shared caches) ran BPM's batches 1.5x faster on two
//! cores; another (AMD EPYC) ran them 1.3x slower, and its playback step
//! at 30 Hz slower too, though twice as fast back to back. So the callers
//! time both ways on their first runs and keep the faster. Both ways give
//! the same bits (the halves are split and added alike), so the choice
//! changes only time.

use std::time::{Duration, Instant};

/// Alternates two cores and one over its first `2 * trials` runs, then
/// keeps the one whose median run was faster.
#[derive(Clone, Debug)]
pub struct CoreChoice {
    /// Runs of each kind to time before choosing.
    trials: usize,
    /// Run times with two cores, then with one.
    timed: [Vec<Duration>; 2],
    /// The choice, once made: whether to use two cores.
    chosen: Option<bool>,
}

impl CoreChoice {
    /// A choice to make over `trials` runs of each kind; with
    /// `two_cores_there` false, always one core and nothing timed.
    pub fn new(two_cores_there: bool, trials: usize) -> CoreChoice {
        let trials = trials.max(1);
        CoreChoice {
            trials,
            // Room for every trial: a playback step allocates nothing.
            timed: [Vec::with_capacity(trials), Vec::with_capacity(trials)],
            chosen: (!two_cores_there).then_some(false),
        }
    }

    /// Whether the next run uses two cores.
    pub fn next(&self) -> bool {
        match self.chosen {
            Some(chosen) => chosen,
            // Alternating, two cores first.
            None => self.timed[0].len() <= self.timed[1].len(),
        }
    }

    /// The choice, once made (`None` while still timing).
    pub fn chosen(&self) -> Option<bool> {
        self.chosen
    }

    /// Runs `work` the way [`next`](Self::next) says (`work` is told
    /// whether to use two cores), timing it while the choice is open.
    pub fn run<T>(&mut self, work: impl FnOnce(bool) -> T) -> T {
        let two_cores = self.next();
        if self.chosen.is_some() {
            return work(two_cores);
        }
        let started = Instant::now();
        let result = work(two_cores);
        self.record(two_cores, started.elapsed());
        result
    }

    /// Notes a run's time; chooses once both kinds have had their trials.
    pub fn record(&mut self, two_cores: bool, took: Duration) {
        if self.chosen.is_some() {
            return;
        }
        self.timed[usize::from(!two_cores)].push(took);
        if self.timed.iter().all(|times| times.len() >= self.trials) {
            let [with, without] = &mut self.timed;
            self.chosen = Some(median(with) < median(without));
        }
    }
}

fn median(times: &mut [Duration]) -> Duration {
    times.sort();
    times[times.len() / 2]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(millis: f64) -> Duration {
        Duration::from_secs_f64(millis / 1e3)
    }

    #[test]
    fn keeps_whichever_its_trials_found_faster() {
        for (two_core_ms, keeps_two) in [(2.0, true), (4.0, false)] {
            let mut cores = CoreChoice::new(true, 3);
            let mut tried = Vec::new();
            for _ in 0..6 {
                let two = cores.next();
                tried.push(two);
                cores.record(two, ms(if two { two_core_ms } else { 3.0 }));
            }
            assert_eq!(
                tried,
                [true, false, true, false, true, false],
                "alternating"
            );
            assert_eq!(cores.chosen(), Some(keeps_two));
            for _ in 0..10 {
                assert_eq!(cores.run(|two| two), keeps_two);
            }
        }
    }

    #[test]
    fn one_slow_trial_does_not_decide() {
        let mut cores = CoreChoice::new(true, 3);
        for took in [50.0, 3.0, 2.0, 3.0, 2.0, 3.0] {
            let two = cores.next();
            cores.record(two, ms(took));
        }
        assert_eq!(cores.chosen(), Some(true));
    }

    #[test]
    fn without_a_second_core_nothing_is_tried() {
        let mut cores = CoreChoice::new(false, 3);
        assert_eq!(cores.chosen(), Some(false));
        for _ in 0..4 {
            assert!(!cores.run(|two| two));
        }
    }
}
