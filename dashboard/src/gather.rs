//! Asking the registry and the trainer how things stand, with the same
//! read-only requests `vtp cells`, `vtp rollouts`, `vtp history`, `vtp
//! models`, `vtp jobs` and `vtp demos` send.

use crate::view::{RegistryAnswers, SourceState, TrainerAnswers};
use vtp_registry::client::RegistryClient;
use vtp_trainer::client::TrainerClient;

/// Newest playbacks asked for: enough for every cell's last one in a
/// large fleet.
pub const PLAYBACKS_ASKED: u32 = 500;
/// Newest episodes asked for.
pub const EPISODES_ASKED: u32 = 200;

/// The registry's answers, or why it did not give them all.
pub async fn registry(client: &RegistryClient) -> Result<RegistryAnswers, String> {
    let (cells, rollouts, history, models, playbacks) = tokio::join!(
        client.cells(),
        client.rollouts(false),
        client.history(None, None),
        client.models(),
        client.playbacks(None, PLAYBACKS_ASKED),
    );
    let text = |error: vtp_registry::client::ClientError| error.to_string();
    let models = models.map_err(text)?;
    let mut field = Vec::with_capacity(models.len());
    for model in &models {
        field.push((
            model.clone(),
            client.field_results(&model.name).await.map_err(text)?,
        ));
    }
    Ok(RegistryAnswers {
        cells: cells.map_err(text)?,
        rollouts: rollouts.map_err(text)?,
        history: history.map_err(text)?,
        models,
        field,
        playbacks: playbacks.map_err(text)?,
    })
}

/// The trainer's answers, or why it did not give them all.
pub async fn trainer(client: &TrainerClient) -> Result<TrainerAnswers, String> {
    let (jobs, episodes) = tokio::join!(
        client.list(None, true),
        client.episodes(None, EPISODES_ASKED)
    );
    let text = |error: vtp_trainer::client::ClientError| error.to_string();
    Ok(TrainerAnswers {
        jobs: jobs.map_err(text)?,
        episodes: episodes.map_err(text)?,
    })
}

/// Keeps `last` (the previous answers) when a source does not answer, and
/// says so in its state.
pub fn settle<T>(
    last: &mut T,
    state: &mut SourceState,
    outcome: Result<T, String>,
    now_unix_ms: u64,
) {
    match outcome {
        Ok(answers) => {
            *last = answers;
            state.answered = true;
            state.problem = None;
            state.last_answer_unix_ms = now_unix_ms;
        }
        Err(problem) => {
            state.answered = false;
            state.problem = Some(problem);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_silent_source_keeps_its_last_answers_and_says_why() {
        let mut last = 3;
        let mut state = SourceState::default();
        settle(&mut last, &mut state, Ok(5), 100);
        assert_eq!(
            (last, state.answered, state.last_answer_unix_ms),
            (5, true, 100)
        );
        settle(
            &mut last,
            &mut state,
            Err("no registry answered".into()),
            200,
        );
        assert_eq!(last, 5, "the last answers stay shown");
        assert!(!state.answered);
        assert_eq!(state.problem.as_deref(), Some("no registry answered"));
        assert_eq!(state.last_answer_unix_ms, 100, "when it last answered");
        settle(&mut last, &mut state, Ok(6), 300);
        assert_eq!(state.problem, None);
    }
}
