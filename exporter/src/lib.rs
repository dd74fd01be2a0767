//! hdvpd-export: builds runtime weights files (`init` from the schema's rules,
//! `convert` from a trainer checkpoint).

pub mod convert;
