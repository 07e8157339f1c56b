//! Validated identifiers.
//!
//! An ID ends up inside Zenoh key expressions, file names and SQL rows, so it
//! is checked once, when parsed, and is a distinct type afterwards: a
//! function that takes a [`CellId`] cannot be handed a task name, and never
//! has to re-check for `/`, `*` or an empty string.
//!
//! Grammar (all IDs): 1 to 64 characters of `a-z`, `0-9`, `-`, `_`, starting
//! with a letter or digit. This keeps IDs safe as a single key-expression
//! chunk (no `/ * $ ? #`), as a path component and in a shell.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// Longest accepted ID, in bytes.
pub const MAX_ID_LEN: usize = 64;

/// Why a string is not a valid ID.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum IdError {
    #[error("{kind} must not be empty")]
    Empty { kind: &'static str },
    #[error("{kind} {value:?} is longer than {MAX_ID_LEN} characters")]
    TooLong { kind: &'static str, value: String },
    #[error(
        "{kind} {value:?} has {found:?} at position {position}: use only a-z, 0-9, '-' and '_', starting with a letter or digit"
    )]
    BadCharacter {
        kind: &'static str,
        value: String,
        found: char,
        position: usize,
    },
}

pub(crate) fn validate(kind: &'static str, value: &str) -> Result<(), IdError> {
    if value.is_empty() {
        return Err(IdError::Empty { kind });
    }
    if value.len() > MAX_ID_LEN {
        return Err(IdError::TooLong {
            kind,
            value: value.to_owned(),
        });
    }
    for (position, found) in value.chars().enumerate() {
        let allowed = found.is_ascii_lowercase()
            || found.is_ascii_digit()
            || (position > 0 && (found == '-' || found == '_'));
        if !allowed {
            return Err(IdError::BadCharacter {
                kind,
                value: value.to_owned(),
                found,
                position,
            });
        }
    }
    Ok(())
}

macro_rules! id_type {
    ($(#[$doc:meta])* $name:ident, $kind:literal) => {
        $(#[$doc])*
        #[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
        #[serde(try_from = "String", into = "String")]
        pub struct $name(String);

        impl $name {
            /// The ID as text, as it appears in keys and tables.
            pub fn as_str(&self) -> &str {
                &self.0
            }
        }

        impl FromStr for $name {
            type Err = IdError;
            fn from_str(value: &str) -> Result<Self, IdError> {
                validate($kind, value)?;
                Ok(Self(value.to_owned()))
            }
        }

        impl TryFrom<String> for $name {
            type Error = IdError;
            fn try_from(value: String) -> Result<Self, IdError> {
                validate($kind, &value)?;
                Ok(Self(value))
            }
        }

        impl From<$name> for String {
            fn from(id: $name) -> String {
                id.0
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, formatter: &mut fmt::Formatter<'_>) -> fmt::Result {
                formatter.write_str(&self.0)
            }
        }
    };
}

id_type!(
    /// One robot cell (robot + camera + edge agent), e.g. `cell-1`.
    CellId,
    "cell ID"
);
id_type!(
    /// A taught task of a cell, e.g. `push-block`.
    TaskId,
    "task ID"
);
id_type!(
    /// A model's name in the registry; versions are numbered under it.
    ModelName,
    "model name"
);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accepts_the_grammar() {
        for ok in ["cell-1", "a", "0", "push_block-2", &"x".repeat(64)] {
            assert!(ok.parse::<CellId>().is_ok(), "{ok}");
        }
    }

    #[test]
    fn rejects_what_would_break_a_key_or_path() {
        for bad in [
            "",
            "Cell",
            "a/b",
            "a*",
            "-a",
            "_a",
            "a b",
            "ä",
            "a$",
            &"x".repeat(65),
        ] {
            assert!(bad.parse::<CellId>().is_err(), "{bad:?} accepted");
        }
    }

    #[test]
    fn error_names_the_problem() {
        let error = "a/b".parse::<TaskId>().unwrap_err();
        assert_eq!(
            error,
            IdError::BadCharacter {
                kind: "task ID",
                value: "a/b".into(),
                found: '/',
                position: 1
            }
        );
        assert!(error.to_string().contains("use only a-z"));
    }

    #[test]
    fn deserialisation_validates() {
        let bytes = postcard::to_allocvec(&"BAD/ID".to_string()).unwrap();
        assert!(postcard::from_bytes::<ModelName>(&bytes).is_err());
        let bytes = postcard::to_allocvec(&"good-id".to_string()).unwrap();
        let name: ModelName = postcard::from_bytes(&bytes).unwrap();
        assert_eq!(name.as_str(), "good-id");
    }
}

/// One version of one model, written `NAME@VERSION` (e.g. `push@3`).
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct ModelVersion {
    /// The model's name, shared by all its versions.
    pub name: ModelName,
    /// Its version number: 1 for the first registered, then +1 each time
    /// (never reused).
    pub version: u32,
}

impl ModelVersion {
    /// `name@version`.
    pub fn new(name: ModelName, version: u32) -> ModelVersion {
        ModelVersion { name, version }
    }
}

impl fmt::Display for ModelVersion {
    fn fmt(&self, formatter: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(formatter, "{}@{}", self.name, self.version)
    }
}

/// Why a string is not `NAME@VERSION`.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum ModelVersionError {
    #[error("{0:?} is not NAME@VERSION (e.g. push@3)")]
    NoAt(String),
    #[error("{value:?}: {source}")]
    BadName {
        value: String,
        #[source]
        source: IdError,
    },
    #[error("{0:?}: the version must be a whole number from 1")]
    BadVersion(String),
}

impl FromStr for ModelVersion {
    type Err = ModelVersionError;
    fn from_str(value: &str) -> Result<ModelVersion, ModelVersionError> {
        let (name, version) = value
            .rsplit_once('@')
            .ok_or_else(|| ModelVersionError::NoAt(value.to_owned()))?;
        let name = name.parse().map_err(|source| ModelVersionError::BadName {
            value: value.to_owned(),
            source,
        })?;
        // Digits only and no leading zero: `Display` and `FromStr` agree.
        let canonical = !version.is_empty()
            && version.bytes().all(|b| b.is_ascii_digit())
            && !version.starts_with('0');
        let version = version
            .parse::<u32>()
            .ok()
            .filter(|_| canonical)
            .ok_or_else(|| ModelVersionError::BadVersion(value.to_owned()))?;
        Ok(ModelVersion { name, version })
    }
}
