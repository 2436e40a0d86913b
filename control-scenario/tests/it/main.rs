//! Integration tests of the scenarios and the math they assemble: the paper's scenario end to end, the cycle's
//! stages and the replay runner, allocation-free steps, the arms from URDF against the closed form and
//! Pinocchio's values, and the loader's errors.

mod alloc_free;
mod arm3_urdf;
mod arms;
mod commands;
mod cycle;
mod hold;
mod hostile_input;
mod paper;
mod pin_fixtures;
mod replay;
mod urdf_errors;
