//! What the benches share and the study does not: the CPU's readings from `/proc` (`cpu`) and
//! the ratios and table read out of a `blendlab bench --json` object (`table`).

pub mod cpu;
pub mod table;
