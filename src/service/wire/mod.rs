//! The wire formats: every conversion between the service's types and the
//! proto (`proto`) or the JSON API (`json`) lives here, one module per
//! format; handlers only call them. Both formats use one vocabulary, the
//! proto's field names.

pub mod errors;
pub mod frame;
pub mod json;
pub mod proto;
