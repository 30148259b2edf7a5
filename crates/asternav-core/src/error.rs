//! The crate's typed errors. Every variant names what was wrong and, for files, which file.

use std::path::PathBuf;

/// Result alias for this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong in `asternav-core`.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A parameter is outside its physical or supported range.
    #[error("invalid {name}: {reason}")]
    InvalidParameter {
        /// Which parameter, with its unit (e.g. `focus_distance_m`).
        name: &'static str,
        /// What is wrong with it.
        reason: String,
    },

    /// A configuration document (JSON) could not be parsed.
    #[error("invalid {what}: {reason}")]
    InvalidConfig {
        /// What kind of document (e.g. "camera config").
        what: &'static str,
        /// The parser's message.
        reason: String,
    },

    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The underlying I/O error.
        source: std::io::Error,
    },

    /// A PSF bank folder or its manifest is malformed.
    #[error("PSF bank {}: {reason}", path.display())]
    Bank {
        /// The offending file (or the bank folder when no single file is to blame).
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },

    /// An image file could not be decoded or is not what was expected.
    #[error("image {}: {reason}", path.display())]
    Image {
        /// The image file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
}

impl Error {
    /// Shorthand for [`Error::InvalidParameter`].
    pub fn invalid(name: &'static str, reason: impl Into<String>) -> Self {
        Self::InvalidParameter {
            name,
            reason: reason.into(),
        }
    }

    /// Shorthand for [`Error::Io`].
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }

    /// Shorthand for [`Error::Bank`].
    pub fn bank(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        Self::Bank {
            path: path.into(),
            reason: reason.into(),
        }
    }
}

/// Checks that `value` is finite and strictly positive.
pub(crate) fn require_positive(name: &'static str, value: f64) -> Result<()> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(Error::invalid(
            name,
            format!("must be finite and > 0, got {value}"),
        ))
    }
}
