//! Figures, comparisons, ablations and sweeps on top of formation-core.
#![warn(missing_docs)]
