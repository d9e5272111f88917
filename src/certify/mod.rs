//! Portions, targets, losses, the stage loop and the `Certificate` value.
