//! The mvs crate's integration tests, gathered into one binary (one link
//! instead of one per file). `fuzz_readers.rs` stays alone: its counting
//! allocator is process-wide (and sized for it); `pool_reuse.rs` reads the
//! pool's process-wide counters, so its test runs alone in a child process.
//! Run one file's tests with
//! `cargo test --release -p mvs --test it reconstruct::`.

mod common;
mod model_support;

mod analyze_preservation;
mod audit;
mod cli_bench;
mod cli_demo;
mod cli_forward;
mod cli_fuse;
mod cli_infer;
mod doc_citations;
mod eval_tracks;
mod fusion_synth;
mod hostile_inputs;
mod import_colmap;
mod import_middlebury;
mod import_torch;
mod io_errors;
mod io_fuzz;
mod io_roundtrip;
mod middlebury;
mod model_golden;
mod model_gradcheck;
mod model_units;
mod one_run;
mod pool_reuse;
mod reconstruct;
mod reliability;
mod synth_corpus;
mod synth_rich;
mod synth_scene;
mod train;
