//! Errors of the core, in words a caller can act on.

use thiserror::Error;

/// Everything the core can report instead of a result.
#[derive(Debug, Error)]
pub enum CoreError {
    /// An argument has the wrong size, range or content.
    #[error("invalid argument `{argument}`: {message}")]
    InvalidInput {
        /// Name of the argument as the caller sees it.
        argument: &'static str,
        /// What was expected and what was found.
        message: String,
    },
    /// A model file is not a ppf-meam model, is damaged, or comes from a newer version.
    #[error("model file {path}: {message}")]
    ModelFile {
        /// The path of the file.
        path: String,
        /// Why it was refused.
        message: String,
    },
    /// The operating system refused a read or write.
    #[error("i/o error on {path}: {source}")]
    Io {
        /// The path involved.
        path: String,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
}

/// Result with [`CoreError`].
pub type Result<T> = std::result::Result<T, CoreError>;

/// Shorthand for an [`CoreError::InvalidInput`].
pub(crate) fn invalid(argument: &'static str, message: impl Into<String>) -> CoreError {
    CoreError::InvalidInput {
        argument,
        message: message.into(),
    }
}
