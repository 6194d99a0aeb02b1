//! The estimator. So far: static initialisation (the sliding-window optimiser is the next step).

pub mod static_init;
