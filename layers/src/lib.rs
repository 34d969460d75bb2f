//! `layers`: convolutions, batch norm, sampling, parameters, Adam, checkpoints.
