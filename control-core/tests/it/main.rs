//! Integration tests of the control core: the paper's scenario end to end, allocation-free steps, the arms from URDF
//! against Pinocchio's values and the loader's errors.

mod alloc_free;
mod arms;
mod hold;
mod hostile_input;
mod paper;
mod pin_fixtures;
mod urdf_errors;
