//! The error type shared by every wmrun interface.

use thiserror::Error;

/// Result alias used throughout wmrun.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong inside an env, world model, policy or the runtime.
///
/// Every variant carries a message meant for a person: it names the cause and, where
/// possible, what to do about it. Each variant maps to one status code of the C ABI
/// (see [`Error::status`]), so errors survive the trip through a plugin boundary.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum Error {
    /// A configuration value is missing, unknown or of the wrong type. `key` is the dotted path.
    #[error("config error at `{key}`: {message}")]
    Config {
        /// Dotted path of the offending key (`env.goal_radius`), or `<root>`.
        key: String,
        /// What is wrong and what was expected.
        message: String,
    },
    /// `step` was called before `reset`, or after the episode ended.
    #[error("the episode has ended or was never started: call reset() before step() ({0})")]
    NeedsReset(String),
    /// A plugin panicked; the message is the panic payload. The instance is now poisoned.
    #[error("plugin panicked: {0}")]
    Panic(String),
    /// The instance panicked earlier and may only be dropped.
    #[error("this instance panicked earlier and can only be destroyed (first panic: {0})")]
    Poisoned(String),
    /// A value does not fit a space, a shape or a dtype.
    #[error("shape or space mismatch: {0}")]
    Shape(String),
    /// The operation is not provided by this implementation.
    #[error("not supported: {0}")]
    Unsupported(String),
    /// An environment produced an invalid value (NaN reward, non-finite observation, ...).
    #[error("invalid value from env: {0}")]
    InvalidValue(String),
    /// Loading a plugin library failed.
    #[error("plugin load error: {0}")]
    Load(String),
    /// A file could not be read or written.
    #[error("i/o error: {0}")]
    Io(String),
    /// Any other failure, with its explanation.
    #[error("{0}")]
    Other(String),
}

impl Error {
    /// A config error at `key`.
    pub fn config(key: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Config {
            key: key.into(),
            message: message.into(),
        }
    }

    /// A free-form error.
    pub fn other(message: impl Into<String>) -> Self {
        Error::Other(message.into())
    }

    /// The C ABI status code of this error (see `wmrun_plugin.h`).
    pub fn status(&self) -> i32 {
        match self {
            Error::Other(_) | Error::Load(_) => crate::status::ERROR,
            Error::Panic(_) => crate::status::PANIC,
            Error::Config { .. } => crate::status::CONFIG,
            Error::NeedsReset(_) => crate::status::NEEDS_RESET,
            Error::Poisoned(_) => crate::status::POISONED,
            Error::Unsupported(_) => crate::status::UNSUPPORTED,
            Error::Shape(_) => crate::status::SHAPE,
            Error::InvalidValue(_) => crate::status::INVALID_VALUE,
            Error::Io(_) => crate::status::IO,
        }
    }

    /// Rebuilds an error from a C ABI status code and its message.
    ///
    /// A config error's message is expected as `key: message` (how [`Error::abi_message`]
    /// writes it).
    pub fn from_status(status: i32, message: String) -> Self {
        use crate::status as s;
        match status {
            s::PANIC => Error::Panic(message),
            s::CONFIG => match message.split_once(": ") {
                Some((key, msg)) if !key.contains(' ') => Error::config(key, msg),
                _ => Error::config("<root>", message),
            },
            s::NEEDS_RESET => Error::NeedsReset(message),
            s::POISONED => Error::Poisoned(message),
            s::UNSUPPORTED => Error::Unsupported(message),
            s::SHAPE => Error::Shape(message),
            s::INVALID_VALUE => Error::InvalidValue(message),
            s::IO => Error::Io(message),
            _ => Error::Other(message),
        }
    }

    /// The message carried across the C ABI for this error (the inverse of [`Error::from_status`]).
    pub fn abi_message(&self) -> String {
        match self {
            Error::Config { key, message } => format!("{key}: {message}"),
            Error::NeedsReset(m)
            | Error::Panic(m)
            | Error::Poisoned(m)
            | Error::Shape(m)
            | Error::Unsupported(m)
            | Error::InvalidValue(m)
            | Error::Load(m)
            | Error::Io(m)
            | Error::Other(m) => m.clone(),
        }
    }

    /// Prefixes the key of a config error (`goal` becomes `env.goal`); other errors are unchanged.
    pub fn in_section(self, section: &str) -> Self {
        match self {
            Error::Config { key, message } if key == "<root>" => Error::config(section, message),
            Error::Config { key, message } => Error::config(format!("{section}.{key}"), message),
            other => other,
        }
    }
}

impl From<std::io::Error> for Error {
    fn from(e: std::io::Error) -> Self {
        Error::Io(e.to_string())
    }
}

impl From<serde_json::Error> for Error {
    fn from(e: serde_json::Error) -> Self {
        Error::Other(format!("JSON error: {e}"))
    }
}

/// Status codes of the C ABI. `OK` is zero; every other value is an error kind.
pub mod status {
    /// Success.
    pub const OK: i32 = 0;
    /// A generic failure; the message says what happened.
    pub const ERROR: i32 = 1;
    /// The plugin panicked (or, in C, crashed in a way it caught); the instance is poisoned.
    pub const PANIC: i32 = 2;
    /// The configuration was rejected; the message is `key: reason`.
    pub const CONFIG: i32 = 3;
    /// `step` without a running episode.
    pub const NEEDS_RESET: i32 = 4;
    /// The instance panicked earlier and can only be destroyed.
    pub const POISONED: i32 = 5;
    /// The operation is not provided.
    pub const UNSUPPORTED: i32 = 6;
    /// A tensor had the wrong shape or dtype.
    pub const SHAPE: i32 = 7;
    /// An invalid value (NaN, out of range) was produced or received.
    pub const INVALID_VALUE: i32 = 8;
    /// A file could not be read or written.
    pub const IO: i32 = 9;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn status_round_trip_keeps_kind_and_key() {
        let errors = [
            Error::config("env.goal", "expected a number"),
            Error::NeedsReset("x".into()),
            Error::Panic("boom".into()),
            Error::Poisoned("boom".into()),
            Error::Shape("s".into()),
            Error::Unsupported("u".into()),
            Error::InvalidValue("nan".into()),
            Error::Io("disk".into()),
            Error::Other("o".into()),
        ];
        for e in errors {
            let back = Error::from_status(e.status(), e.abi_message());
            assert_eq!(back, e);
        }
    }

    #[test]
    fn in_section_prefixes_config_keys() {
        let e = Error::config("goal", "bad").in_section("env");
        assert_eq!(e, Error::config("env.goal", "bad"));
        assert_eq!(
            Error::config("<root>", "bad").in_section("env"),
            Error::config("env", "bad")
        );
    }
}
