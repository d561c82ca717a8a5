//! What is asked of a study once it has run: cross-subject evaluation (`cross_subject`),
//! counterfactual replay of a recorded session (`counterfactual`), the plots (`plots`) and the
//! report written into a study directory (`report`). Built on `run`, whose results they read.

pub mod counterfactual;
pub mod cross_subject;
pub mod plots;
pub mod report;
