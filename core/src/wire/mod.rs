//! The wire: everything a study's processes say to each other. The message types
//! (`protocol`), their key expressions and size limits (`keyspace`), the records a station's
//! session produces and a worker reports (`record`), the loop's latency samples those records
//! carry (`latency`) and the protocol's wall clock (`time`). The bottom of the core: it uses
//! no other module of it. The access rules that derive from the key space are a deployment's,
//! in `study::access`.

pub mod keyspace;
pub mod latency;
pub mod protocol;
pub mod record;
pub mod time;
