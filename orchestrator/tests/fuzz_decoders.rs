//! Every decoder of the wire protocol (and the study-file and snapshot readers a process meets)
//! against many random and mutated inputs: each one is refused with a reason or accepted, never
//! a panic. Seeded, so a failure names an input that can be replayed.

use blendlab_agents::sac::{Sac, SacConfig};
use blendlab_agents::snapshot::Policy;
use blendlab_core::study::{PAPER_STUDY, Study};
use blendlab_core::wire::protocol::{
    self, ControlBody, DecisionBody, EmotionBody, Envelope, GameStateBody, LearnerStatusBody, PolicyHeader,
    StationStatusBody, TransitionBody, limits,
};
use blendlab_env::rng::Rng;
use blendlab_orchestrator::clock::ClockRequest;
use serde::Serialize;

/// Mutated inputs per seed message.
const MUTANTS: usize = 20_000;

fn envelope<T>(body: T) -> Envelope<T> {
    Envelope {
        protocol_version: protocol::PROTOCOL_VERSION,
        study: "fuzz".into(),
        session: "s-1".into(),
        subject: "p01".into(),
        station: "st-p01".into(),
        seq: 7,
        t_unix_s: 1.7e9,
        body,
    }
}

fn json<T: Serialize>(value: &T) -> Vec<u8> {
    serde_json::to_vec(value).expect("json")
}

/// One mutation of `seed`, drawn from `rng`.
fn mutate(seed: &[u8], rng: &mut Rng) -> Vec<u8> {
    let mut out = seed.to_vec();
    let byte = |rng: &mut Rng| rng.integers(0, 256) as u8;
    let pos = |rng: &mut Rng, len: usize| rng.integers(0, len.max(1) as i64) as usize;
    for _ in 0..rng.integers(1, 4) {
        match rng.integers(0, 10) {
            0 if !out.is_empty() => {
                let i = pos(rng, out.len());
                out[i] ^= 1 << rng.integers(0, 8);
            }
            1 => {
                let i = pos(rng, out.len() + 1).min(out.len());
                out.insert(i, byte(rng));
            }
            2 if !out.is_empty() => {
                let i = pos(rng, out.len());
                out.remove(i);
            }
            3 => out.truncate(pos(rng, out.len() + 1)),
            4 => {
                // A JSON-looking splice: tokens that change types and sizes.
                let tokens: [&[u8]; 12] = [
                    b"null",
                    b"-1",
                    b"1e309",
                    b"\"\"",
                    b"[]",
                    b"{}",
                    b"true",
                    b"18446744073709551616",
                    b"NaN",
                    b"\"\\ud800\"",
                    b"0.5",
                    b"\"protocol_version\":1",
                ];
                let token = tokens[rng.integers(0, tokens.len() as i64) as usize];
                let i = pos(rng, out.len() + 1).min(out.len());
                out.splice(i..i, token.iter().copied());
            }
            5 => {
                // Duplicate a slice (repeated keys, doubled arrays).
                if out.len() > 2 {
                    let a = pos(rng, out.len());
                    let b = (a + pos(rng, 64)).min(out.len());
                    let copy = out[a..b].to_vec();
                    out.splice(b..b, copy);
                }
            }
            6 => out = (0..rng.integers(0, 300)).map(|_| byte(rng)).collect(),
            7 => {
                let depth = rng.integers(100, 5000) as usize;
                out = [vec![b'['; depth], vec![b']'; depth]].concat();
            }
            8 if !out.is_empty() => {
                let i = pos(rng, out.len());
                let digit = b'0' + rng.integers(0, 10) as u8;
                out[i] = digit;
            }
            _ => out.extend((0..rng.integers(0, 8)).map(|_| byte(rng))),
        }
    }
    out
}

/// Runs `decode` on `seed` (which must decode) and on its mutants; returns inputs tried.
fn fuzz(name: &str, seed: &[u8], stream: u64, decode: impl Fn(&[u8]) -> Result<(), String>) -> usize {
    decode(seed).unwrap_or_else(|e| panic!("{name}: the valid seed was refused: {e}"));
    let mut rng = Rng::derived(0xF022, stream);
    for i in 0..MUTANTS {
        let input = mutate(seed, &mut rng);
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| decode(&input)));
        assert!(
            outcome.is_ok(),
            "{name}: mutant {i} (stream {stream}) panicked: {:?}",
            String::from_utf8_lossy(&input)
        );
    }
    MUTANTS + 1
}

fn reason(e: protocol::WireError) -> String {
    e.reason().to_string()
}

#[test]
#[allow(clippy::too_many_lines)] // one scenario, read top to bottom
fn no_input_makes_a_decoder_panic() {
    let mut tried = 0;
    let probs = blendlab_perception::emotion::EMOTION_CLASSES.iter().map(|c| ((*c).to_string(), 1.0 / 7.0)).collect();
    let emotion = json(&envelope(EmotionBody { probs: Some(probs), model_id: "m".into() }));
    tried += fuzz("emotion", &emotion, 1, |b| {
        protocol::decode::<EmotionBody>("fuzz", b, limits::EMOTION).map(|_| ()).map_err(reason)
    });
    let decision = json(&envelope(DecisionBody {
        decision_index: 3,
        game_step: 150,
        action: 0.3,
        controller: "human".into(),
        policy_version: 2,
        stale_emotion: false,
    }));
    tried += fuzz("decision", &decision, 2, |b| {
        protocol::decode::<DecisionBody>("fuzz", b, limits::DECISION).map(|_| ()).map_err(reason)
    });
    let transition = json(&envelope(TransitionBody {
        agent: "p01".into(),
        decision_index: 3,
        obs: vec![0.1; 7],
        action: vec![0.2],
        reward: -12.5,
        next_obs: vec![0.2; 7],
        terminated: false,
        truncated: true,
        partial_trial: false,
        ..Default::default()
    }));
    tried += fuzz("transition", &transition, 3, |b| {
        protocol::decode::<TransitionBody>("fuzz", b, limits::TRANSITION).map(|_| ()).map_err(reason)
    });
    let state = json(&envelope(GameStateBody {
        phase: "training".into(),
        trial: 0,
        game_step: 10,
        lander: vec![0.0; 8],
        disturbed: true,
        controller: "autopilot".into(),
        trial_reward: -3.0,
        outcome: Some("crash".into()),
        scene: Some(blendlab_core::wire::protocol::SceneBody {
            scene_version: blendlab_core::wire::protocol::SCENE_VERSION,
            episode: 2,
            terrain: Some(vec![[0.0, 2.0], [2.0, 2.1], [4.0, 3.3]]),
            hull: vec![[9.5, 4.0], [10.5, 4.0], [10.4, 4.5]],
            legs: [vec![[10.6, 3.8], [10.7, 3.8]], vec![[9.3, 3.8], [9.4, 3.8]]],
            main_power: 0.75,
            side_power: 0.0,
            side_direction: 1,
        }),
    }));
    tried += fuzz("state", &state, 4, |b| {
        protocol::decode::<GameStateBody>("fuzz", b, limits::GAME_STATE).map(|_| ()).map_err(reason)
    });
    let status = json(&envelope(StationStatusBody::new("training", "p01")));
    tried += fuzz("status", &status, 5, |b| {
        protocol::decode::<StationStatusBody>("fuzz", b, limits::STATUS).map(|_| ()).map_err(reason)
    });
    let learner = json(&LearnerStatusBody {
        agent: "p01".into(),
        policy_version: 1,
        transitions_ingested: 1,
        gradient_steps: 1,
        replay_size: 1,
        offline_done_trials: 0,
        alpha: 1.0,
        critic_loss: Some(0.1),
        actor_loss: None,
        entropy: None,
        duplicates_total: 0,
        rejected: Default::default(),
        partial_trials: vec![protocol::PartialTrial {
            subject: "p01".into(),
            session: "p01-a1".into(),
            trial: 1,
            transitions: 3,
        }],
        trained_on_forgotten: vec!["p02".into()],
    });
    tried += fuzz("learner status", &learner, 6, |b| {
        serde_json::from_slice::<LearnerStatusBody>(b).map(|_| ()).map_err(|e| e.to_string())
    });
    let control = json(&ControlBody::OfflineUpdate { agent: "p01".into(), gradient_steps: 10 });
    tried += fuzz("control", &control, 7, |b| {
        serde_json::from_slice::<ControlBody>(b).map(|_| ()).map_err(|e| e.to_string())
    });
    let ack = json(&protocol::AckBody {
        protocol_version: 1,
        study: "fuzz".into(),
        station: "st-p01".into(),
        session: "s-1".into(),
        acked_through: 9,
    });
    tried += fuzz("ack", &ack, 12, |b| {
        serde_json::from_slice::<protocol::AckBody>(b).map(|_| ()).map_err(|e| e.to_string())
    });
    let register = json(&protocol::RegisterBody {
        protocol_version: 1,
        study: "fuzz".into(),
        station: "w1".into(),
        subject: "p01".into(),
        session: "p01-a2".into(),
        first_trial: 1,
    });
    tried += fuzz("register", &register, 13, |b| {
        serde_json::from_slice::<protocol::RegisterBody>(b).map(|_| ()).map_err(|e| e.to_string())
    });
    let command = json(&protocol::WorkerCommand::Assign {
        session: "p01-a1".into(),
        subject: "p01".into(),
        first_stage: 0,
        learner_seed: None,
    });
    tried += fuzz("worker command", &command, 14, |b| {
        serde_json::from_slice::<protocol::WorkerCommand>(b).map(|_| ()).map_err(|e| e.to_string())
    });
    let worker = json(&protocol::WorkerState {
        job_results: None,
        protocol_version: 1,
        study: "fuzz".into(),
        worker: "w1".into(),
        state: "running".into(),
        session: Some("p01-a1".into()),
        subject: Some("p01".into()),
        stages: vec![blendlab_core::wire::record::StageRecord {
            stage: 0,
            training_reward: Some(-3.0),
            evaluation_rewards: vec![1.0, 2.0],
            policy_version: 4,
            gate: None,
        }],
        result: None,
        error: None,
        transitions: vec![r#"{"seq":0}"#.into()],
        transitions_total: Some(1),
    });
    tried += fuzz("worker state", &worker, 15, |b| {
        serde_json::from_slice::<protocol::WorkerState>(b).map(|_| ()).map_err(|e| e.to_string())
    });
    let forget = json(&protocol::ForgetRequest { protocol_version: 1, study: "fuzz".into(), subject: "p01".into() });
    tried += fuzz("forget request", &forget, 17, |b| protocol::ForgetRequest::decode("fuzz", b).map(|_| ()));
    let forgot = json(&protocol::ForgetReply {
        protocol_version: 1,
        study: "fuzz".into(),
        machine: "learner".into(),
        subject: "p01".into(),
        replay_removed: 40,
        agents_marked: vec!["p01".into()],
        ..Default::default()
    });
    tried += fuzz("forget reply", &forgot, 18, |b| {
        serde_json::from_slice::<protocol::ForgetReply>(b).map(|_| ()).map_err(|e| e.to_string())
    });
    // A station's outbox file is read back after a crash: whatever the disk holds.
    let outbox = tempfile::tempdir().expect("dir");
    let file = outbox.path().join("p01-a1.jsonl");
    let record = |seq: u64| {
        let payload = String::from_utf8(transition.clone()).expect("utf8");
        serde_json::json!({"held": {"seq": seq, "key": "blendlab/fuzz/station/st-p01/transition", "subject": "p01",
                                    "payload": payload}})
        .to_string()
    };
    let outbox_seed = format!("{}\n{}\n{{\"acked\":0}}\n", record(0), record(1));
    tried += fuzz("outbox file", outbox_seed.as_bytes(), 19, |b| {
        std::fs::write(&file, b).map_err(|e| e.to_string())?;
        let found = blendlab_orchestrator::station::outbox::read_dir(outbox.path()).map_err(|e| e.to_string())?;
        let _ = std::fs::remove_file(&file);
        drop(found);
        Ok(())
    });
    let clock = json(&ClockRequest { protocol_version: 1, t0_unix_s: 1.0 });
    tried +=
        fuzz("clock", &clock, 8, |b| serde_json::from_slice::<ClockRequest>(b).map(|_| ()).map_err(|e| e.to_string()));

    // A real policy frame, decoded down to a usable actor.
    let agent = Sac::new(SacConfig { hidden: vec![8], ..Default::default() }, tch::Device::Cpu).expect("sac");
    let snapshot = agent.policy_snapshot();
    let header = PolicyHeader {
        protocol_version: protocol::PROTOCOL_VERSION,
        study: "fuzz".into(),
        agent: "p01".into(),
        policy_version: 1,
        snapshot_bytes: snapshot.len() as u64,
        ingested_through: None,
        offline_done_trials: 0,
        warmup: true,
        transitions_ingested: 0,
        gradient_steps: 0,
        published_unix_s: 0.0,
        learner_started_unix_ms: 1,
        gate: None,
    };
    let frame = protocol::encode_policy(&header, &snapshot);
    tried += fuzz("policy frame", &frame, 9, |b| {
        let (_, snapshot) = protocol::decode_policy("fuzz", b).map_err(reason)?;
        Policy::from_snapshot(snapshot, 7, 1, tch::Device::Cpu).map(|_| ()).map_err(|e| e.to_string())
    });
    tried += fuzz("snapshot", &snapshot, 10, |b| {
        Policy::from_snapshot(b, 7, 1, tch::Device::Cpu).map(|_| ()).map_err(|e| e.to_string())
    });

    // Study files come from users: the paper's, mutated.
    tried += fuzz("study file", PAPER_STUDY.as_bytes(), 11, |b| {
        let text = String::from_utf8_lossy(b);
        Study::parse(&text, "fuzz.toml", None).map(|_| ()).map_err(|e| e.to_string())
    });
    let six = include_str!("../../studies/six-subjects.toml");
    tried += fuzz("orchestrated study file", six.as_bytes(), 16, |b| {
        let text = String::from_utf8_lossy(b);
        Study::parse(&text, "fuzz.toml", None).map(|_| ()).map_err(|e| e.to_string())
    });
    eprintln!("{tried} inputs tried, none panicked");
    assert!(tried > 200_000);
}
