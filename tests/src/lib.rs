//! End-to-end tests of seam.
