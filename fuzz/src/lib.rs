//! The fuzz harnesses, one module per target in `fuzz_targets/`. Each `run(&[u8])` turns the
//! fuzzer's bytes into a parser's input, calls the library as the runtime does, and panics
//! when a result breaks a promise of the library (beyond "no panic": bounds, round trips,
//! the state it keeps).
//!
//! The targets only call these functions, and `crates/asternav-core/tests/fuzz_regressions.rs`
//! includes the same files by path to replay the committed inputs in `cargo test`. So a
//! harness reaches its helpers as `crate::input`, which both crates provide.

pub mod bank_manifest;
pub mod frame_decoders;
pub mod input;
pub mod mavlink_stream;
pub mod onboard_config;
pub mod telemetry_decoder;
