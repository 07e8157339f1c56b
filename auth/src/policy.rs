//! Which role may do what: the one table.
//!
//! Reads (listing models, jobs, history; downloading an artifact) are not
//! here: who may read at all is the router's access control ([`crate::acl`]).
//! Everything that changes state is a signed request, checked here by the
//! service that carries it out.

use std::fmt;
use vtp_proto::auth::{Credential, Role};
use vtp_proto::ids::CellId;

/// A state change a signed request asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Action<'a> {
    /// Queue a training job.
    SubmitJob,
    /// Cancel or stop a job.
    CancelJob,
    /// Upload an artifact to register.
    UploadArtifact,
    /// Register a model version.
    RegisterModel,
    /// Start a rollout.
    StartRollout,
    /// Roll a cell or a rollout back.
    Rollback,
    /// Report for a cell (what it did with an order, how a playback
    /// ended): only that cell.
    ReportDeployment(&'a CellId),
}

impl Action<'_> {
    /// The roles that may do it.
    pub fn roles(&self) -> &'static [Role] {
        match self {
            Action::SubmitJob | Action::CancelJob => &[Role::Operator],
            // The trainer registers the models of the jobs operators submitted.
            Action::UploadArtifact | Action::RegisterModel => &[Role::Operator, Role::Trainer],
            Action::StartRollout | Action::Rollback => &[Role::FleetManager],
            Action::ReportDeployment(_) => &[Role::Cell],
        }
    }
}

impl fmt::Display for Action<'_> {
    fn fmt(&self, formatter: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Action::SubmitJob => formatter.write_str("submit training jobs"),
            Action::CancelJob => formatter.write_str("cancel training jobs"),
            Action::UploadArtifact => formatter.write_str("upload models"),
            Action::RegisterModel => formatter.write_str("register models"),
            Action::StartRollout => formatter.write_str("start rollouts"),
            Action::Rollback => formatter.write_str("roll cells back"),
            Action::ReportDeployment(cell) => write!(formatter, "report for {cell}"),
        }
    }
}

/// A credential holder asked for what its role does not allow.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{name} ({role}) may not {action}: that takes {needed}")]
pub struct Forbidden {
    /// Who asked.
    pub name: String,
    /// As what.
    pub role: Role,
    /// What, in words.
    pub action: String,
    /// Who may, in words.
    pub needed: String,
}

/// Whether `credential` may do `action`.
pub fn authorize(credential: &Credential, action: Action<'_>) -> Result<(), Forbidden> {
    let forbidden = |needed: String| Forbidden {
        name: credential.name.to_string(),
        role: credential.role,
        action: action.to_string(),
        needed,
    };
    let roles = action.roles();
    if !roles.contains(&credential.role) {
        let names: Vec<&str> = roles.iter().map(|role| role.name()).collect();
        return Err(forbidden(format!("the {} role", names.join(" or "))));
    }
    if let Action::ReportDeployment(cell) = action {
        // A cell speaks for itself only: its credential's name is its ID.
        if credential.name.as_str() != cell.as_str() {
            return Err(forbidden(format!("{cell}'s own credential")));
        }
    }
    Ok(())
}
