//! `autograd`: reverse-mode automatic differentiation on an arena tape.
