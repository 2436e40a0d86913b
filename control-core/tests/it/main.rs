//! Integration tests of the control core: the paper's scenario end to end, allocation-free steps.

mod alloc_free;
mod hold;
mod paper;
