//! The test beds, each an exact port of its Python package.

pub mod lbf;
pub mod rware;
