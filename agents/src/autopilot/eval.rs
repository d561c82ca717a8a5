//! The autopilot's evaluation: long flights (time limit off) from the reset state and from the
//! hand-over set, all stepped together so that one batched forward pass serves every flight.

use blendlab_env::rng::Rng;
use blendlab_env::{Action, EnvError, LanderConfig, LunarLander, Outcome};
use serde::Serialize;

use super::handover::{HandoverCase, PrefixPilot, fly_prefix, handover_set};

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalSettings {
    /// Flights from the reset state, and at most as many from the hand-over set.
    pub episodes: usize,
    pub seed: u64,
    pub steps_per_run: u32,
    /// Fly every case of the hand-over set instead of a seeded sample of `episodes`.
    pub all_handover_cases: bool,
    pub threads: usize,
    /// Report every flight's outcome in `cases`.
    pub report_cases: bool,
}

impl Default for EvalSettings {
    fn default() -> Self {
        Self {
            episodes: 200,
            seed: 0,
            steps_per_run: 10_000,
            all_handover_cases: false,
            threads: 1,
            report_cases: false,
        }
    }
}

/// Figures over a set of flights. A flight is airborne when it flew every step without crash,
/// leaving the screen or landing.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FlightSummary {
    pub runs: usize,
    pub airborne_fraction: f64,
    pub landed_fraction: f64,
    pub crash_fraction: f64,
    pub out_of_bounds_fraction: f64,
    /// Gymnasium's standard reward per 1000 steps flown (terminal rewards included).
    pub reward_per_1000_steps: f64,
    /// The same, over steps 1000.. of each flight (the settled hover's cost).
    pub settled_reward_per_1000_steps: Option<f64>,
    pub hover_reward_per_1000_steps: f64,
    /// Share of steps with the main engine firing.
    pub main_engine_fraction: f64,
    pub mean_steps_flown: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AutopilotEval {
    pub settings: EvalSettings,
    /// Size of the whole hand-over set.
    pub handover_set_size: usize,
    #[serde(flatten)]
    pub overall: FlightSummary,
    pub from_reset: FlightSummary,
    pub from_handover: FlightSummary,
    /// The hand-over flights split by who flew the prefix (`heuristic`, `random`).
    pub from_handover_by_pilot: std::collections::BTreeMap<String, FlightSummary>,
    /// Every flight, when `report_cases` was asked for.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub cases: Vec<CaseResult>,
}

impl AutopilotEval {
    /// The flights as a text table, one line per start (`what` names the policy flown).
    pub fn table(&self, what: &str) -> String {
        let line = |name: &str, s: &FlightSummary| {
            format!(
                "{name:<13} {:>5} runs  airborne {:>6.1}%  landed {:>5.1}%  crash {:>5.1}%  out {:>5.1}%  reward/1000 steps {:>8.1}  main engine {:>4.1}%\n",
                s.runs,
                100.0 * s.airborne_fraction,
                100.0 * s.landed_fraction,
                100.0 * s.crash_fraction,
                100.0 * s.out_of_bounds_fraction,
                s.reward_per_1000_steps,
                100.0 * s.main_engine_fraction
            )
        };
        let mut out =
            format!("{what}: {} steps per flight, seed {}\n", self.settings.steps_per_run, self.settings.seed);
        out.push_str(&line("from reset", &self.from_reset));
        out.push_str(&line("from handover", &self.from_handover));
        for (pilot, summary) in &self.from_handover_by_pilot {
            out.push_str(&line(&format!("  {pilot}"), summary));
        }
        out.push_str(&line("all", &self.overall));
        out
    }
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CaseResult {
    /// `None` for flights from the reset state.
    pub handover: Option<HandoverCase>,
    pub reset_seed: Option<u64>,
    pub outcome: Option<Outcome>,
    pub steps_flown: u32,
}

const SETTLE_STEPS: u32 = 1000;

#[derive(Debug)]
struct Flight {
    lander: LunarLander,
    obs: [f32; 8],
    from_reset: bool,
    prefix_pilot: Option<PrefixPilot>,
    outcome: Option<Outcome>,
    steps: u32,
    reward: f64,
    settled_reward: f64,
    hover_reward: f64,
    main_steps: u32,
}

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error("controller: {0}")]
    Controller(String),
}

/// Seeds of the flights from the reset state: far from 0..199 when `seed` > 0, so that evaluation
/// seeds do not silently repeat across `--seed` values.
fn reset_seed(seed: u64, i: usize) -> u64 {
    (seed << 20) + i as u64
}

/// The hand-over cases flown: a seeded sample of `episodes`, or all.
pub fn handover_sample(set: &[HandoverCase], settings: &EvalSettings) -> Vec<HandoverCase> {
    let mut cases = set.to_vec();
    if settings.all_handover_cases || settings.episodes >= cases.len() {
        return cases;
    }
    let mut rng = Rng::derived(settings.seed, 0x4A0D);
    for i in (1..cases.len()).rev() {
        let j = rng.integers(0, i as i64 + 1) as usize;
        cases.swap(i, j);
    }
    cases.truncate(settings.episodes);
    cases.sort_by_key(|c| (c.pilot as u8, c.seed, c.step));
    cases
}

/// Flies every flight for `steps_per_run` steps under `controller`, which maps a batch of
/// observations (rows of 8) to one discrete action each; `progress` sees the step index.
pub fn evaluate<E: std::fmt::Display>(
    settings: &EvalSettings,
    mut controller: impl FnMut(&[f32]) -> Result<Vec<i64>, E>,
    mut progress: impl FnMut(u32),
) -> Result<AutopilotEval, EvalError> {
    let config = LanderConfig { max_episode_steps: u32::MAX, ..Default::default() };
    let set = handover_set(&config)?;
    let mut flights = Vec::new();
    let mut labels = Vec::new();
    for i in 0..settings.episodes {
        let mut lander = LunarLander::new(config.clone())?;
        let (obs, _) = lander.reset(Some(reset_seed(settings.seed, i)));
        flights.push(Flight::new(lander, obs, None));
        labels.push(CaseResult {
            handover: None,
            reset_seed: Some(reset_seed(settings.seed, i)),
            outcome: None,
            steps_flown: 0,
        });
    }
    for case in handover_sample(&set, settings) {
        if let Some((lander, obs)) = fly_prefix(&config, case.pilot, case.seed, case.step)? {
            flights.push(Flight::new(lander, obs, Some(case.pilot)));
            labels.push(CaseResult { handover: Some(case), reset_seed: None, outcome: None, steps_flown: 0 });
        }
    }
    for t in 0..settings.steps_per_run {
        let active: Vec<usize> = (0..flights.len()).filter(|&i| flights[i].outcome.is_none()).collect();
        if active.is_empty() {
            break;
        }
        let obs: Vec<f32> = active.iter().flat_map(|&i| flights[i].obs).collect();
        let actions = controller(&obs).map_err(|e| EvalError::Controller(e.to_string()))?;
        if actions.len() != active.len() {
            return Err(EvalError::Controller(format!("{} actions for {} flights", actions.len(), active.len())));
        }
        let mut action_of = vec![None; flights.len()];
        for (&i, &a) in active.iter().zip(&actions) {
            action_of[i] = Some(a);
        }
        let results = blendlab_env::parallel::map_mut(&mut flights, settings.threads, |i, flight| {
            action_of[i].map_or(Ok(()), |a| flight.step(Action::Discrete(a), t))
        });
        results.into_iter().collect::<Result<(), EnvError>>()?;
        progress(t);
    }
    let summary =
        |keep: &dyn Fn(&Flight) -> bool| summarise(flights.iter().filter(|f| keep(f)), settings.steps_per_run);
    Ok(AutopilotEval {
        settings: settings.clone(),
        handover_set_size: set.len(),
        overall: summary(&|_| true),
        from_reset: summary(&|f| f.from_reset),
        from_handover: summary(&|f| !f.from_reset),
        from_handover_by_pilot: [PrefixPilot::Heuristic, PrefixPilot::Random]
            .into_iter()
            .map(|p| (p.name().to_string(), summary(&|f| f.prefix_pilot == Some(p))))
            .collect(),
        cases: if settings.report_cases {
            labels
                .into_iter()
                .zip(&flights)
                .map(|(label, f)| CaseResult { outcome: f.outcome, steps_flown: f.steps, ..label })
                .collect()
        } else {
            Vec::new()
        },
    })
}

impl Flight {
    fn new(lander: LunarLander, obs: [f32; 8], prefix_pilot: Option<PrefixPilot>) -> Self {
        Self {
            lander,
            obs,
            from_reset: prefix_pilot.is_none(),
            prefix_pilot,
            outcome: None,
            steps: 0,
            reward: 0.0,
            settled_reward: 0.0,
            hover_reward: 0.0,
            main_steps: 0,
        }
    }

    fn step(&mut self, action: Action, t: u32) -> Result<(), EnvError> {
        let step = self.lander.step(action)?;
        self.steps += 1;
        self.reward += step.reward;
        if t >= SETTLE_STEPS {
            self.settled_reward += step.reward;
        }
        self.hover_reward += step.info.hover_reward;
        self.main_steps += u32::from(step.info.main_power > 0.0);
        self.obs = step.obs;
        if step.terminated {
            self.outcome = step.info.outcome;
        }
        Ok(())
    }
}

fn summarise<'a>(flights: impl Iterator<Item = &'a Flight>, steps_per_run: u32) -> FlightSummary {
    let flights: Vec<&Flight> = flights.collect();
    let runs = flights.len();
    let fraction = |f: &dyn Fn(&Flight) -> bool| {
        if runs == 0 { 0.0 } else { flights.iter().filter(|x| f(x)).count() as f64 / runs as f64 }
    };
    let steps: f64 = flights.iter().map(|f| f64::from(f.steps)).sum();
    let settled_steps: f64 = flights.iter().map(|f| f64::from(f.steps.saturating_sub(SETTLE_STEPS))).sum();
    let per_1000 = |total: f64, steps: f64| if steps > 0.0 { 1000.0 * total / steps } else { 0.0 };
    FlightSummary {
        runs,
        airborne_fraction: fraction(&|f| f.outcome.is_none() && f.steps == steps_per_run),
        landed_fraction: fraction(&|f| f.outcome == Some(Outcome::Landed)),
        crash_fraction: fraction(&|f| f.outcome == Some(Outcome::Crash)),
        out_of_bounds_fraction: fraction(&|f| f.outcome == Some(Outcome::OutOfBounds)),
        reward_per_1000_steps: per_1000(flights.iter().map(|f| f.reward).sum(), steps),
        settled_reward_per_1000_steps: (settled_steps > 0.0)
            .then(|| per_1000(flights.iter().map(|f| f.settled_reward).sum(), settled_steps)),
        hover_reward_per_1000_steps: per_1000(flights.iter().map(|f| f.hover_reward).sum(), steps),
        main_engine_fraction: if steps > 0.0 {
            flights.iter().map(|f| f64::from(f.main_steps)).sum::<f64>() / steps
        } else {
            0.0
        },
        mean_steps_flown: if runs == 0 { 0.0 } else { steps / runs as f64 },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sample_of_the_handover_set_is_a_function_of_the_seed() {
        let config = LanderConfig { max_episode_steps: u32::MAX, ..Default::default() };
        let set = handover_set(&config).expect("set");
        let settings = |seed| EvalSettings { episodes: 50, seed, ..Default::default() };
        let a = handover_sample(&set, &settings(0));
        assert_eq!(a.len(), 50);
        assert_eq!(a, handover_sample(&set, &settings(0)));
        assert_ne!(a, handover_sample(&set, &settings(1)));
        let mut unique = a.clone();
        unique.dedup();
        assert_eq!(unique.len(), 50, "sampled without replacement");
        let all = EvalSettings { all_handover_cases: true, ..settings(0) };
        assert_eq!(handover_sample(&set, &all).len(), set.len());
    }

    #[test]
    fn a_pilot_that_never_fires_crashes_every_flight() {
        let settings = EvalSettings { episodes: 3, steps_per_run: 300, ..Default::default() };
        let eval = evaluate(&settings, |obs| Ok::<_, String>(vec![0; obs.len() / 8]), |_| {}).expect("eval");
        assert_eq!(eval.from_reset.runs, 3);
        assert_eq!(eval.from_reset.crash_fraction, 1.0);
        assert_eq!(eval.overall.airborne_fraction, 0.0);
        assert!(eval.overall.reward_per_1000_steps < -500.0, "{:?}", eval.overall);
        let err = evaluate(&settings, |_| Ok::<_, String>(vec![0]), |_| {}).expect_err("too few actions");
        assert!(err.to_string().contains("1 actions for 6 flights"), "{err}");
    }
}
