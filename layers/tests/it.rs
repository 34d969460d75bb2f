//! The layers crate's integration tests, gathered into one binary. Run one
//! file's tests with `cargo test --release -p layers --test it format_fuzz::`.

mod checkpoint_files;
mod format_fuzz;
