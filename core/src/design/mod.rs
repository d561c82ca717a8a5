//! Designing a study: `study sweep`'s variants of a study file run and tabled side by side
//! (`sweep`) and `study power`'s subjects needed for an effect (`power`). Built on running a
//! study and on its findings; nothing else in the core uses them.

pub mod power;
pub mod sweep;
