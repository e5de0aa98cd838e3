//! The one error type of the core; the bindings map each variant to a Python exception.

use thiserror::Error;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum DipoleError {
    /// An argument has a wrong value (k <= 0, unknown method, mismatched lengths...).
    #[error("{0}")]
    InvalidArgument(String),
    /// The cloud has NaN or infinite coordinates.
    #[error("{count} point(s) have non-finite coordinates (NaN or inf); the first is index {first}")]
    NonFinite { count: usize, first: usize },
    /// The cloud cannot be oriented as given (too few points...).
    #[error("{0}")]
    Degenerate(String),
    /// The caller asked to stop (Ctrl-C).
    #[error("interrupted")]
    Interrupted,
}

pub type Result<T> = std::result::Result<T, DipoleError>;

/// Cooperative cancellation: long loops call `check()` every so often.
pub trait Cancel: Sync {
    /// `Err(Interrupted)` once the caller wants to stop.
    fn check(&self) -> Result<()>;
}

/// Never cancels (pure Rust callers, tests).
pub struct NeverCancel;

impl Cancel for NeverCancel {
    fn check(&self) -> Result<()> {
        Ok(())
    }
}
