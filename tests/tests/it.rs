//! The workspace-level golden tests (PyTorch cases under `fixtures/`),
//! gathered into one binary. Run one file's tests with
//! `cargo test --release -p lamvs-tests --test it golden_network::`.

mod fusion_golden;
mod golden_network;
mod layer_goldens;
mod train_golden;
