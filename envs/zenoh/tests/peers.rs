//! Hostile peers (issue 19): another process on the zenoh network must not drive, close or
//! feed a simulator's session, and with a shared secret a peer without it gets nowhere
//! (the learner's side: `envs/zenoh/workers/tests/peers.rs`). Each test uses its own ports.

use std::time::Duration;
use wm_core::{Env, EnvExt, Tensor};
use wm_env_zenoh::protocol::{self, Body, ErrorCode, Limits, Mode, Reason};
use wm_env_zenoh::{Agent, NetConfig, RemoteEnv, ServeOptions, Server, StreamClient, ZenohEnvConfig};
use wm_zenoh::auth::{Handshake, Secret};
use zenoh::Wait;

fn endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

fn reach() -> Box<dyn Env> {
    let p = wm_env_reach::PLUGINS.iter().find(|p| p.name == "reach").unwrap();
    match p.factory {
        wm_core::Factory::Env(f) => f(&serde_json::json!({"max_steps": 40})).unwrap(),
        _ => unreachable!(),
    }
}

fn serve(name: &str, port: u16, secret_file: Option<std::path::PathBuf>) -> Server {
    let mut opts = ServeOptions::new(name);
    opts.net.listen = Some(vec![endpoint(port)]);
    opts.net.secret_file = secret_file;
    opts.mode = Mode::Lockstep;
    Server::start(reach(), opts).unwrap()
}

fn env_config(id: &str, port: u16) -> ZenohEnvConfig {
    ZenohEnvConfig {
        id: id.into(),
        connect: Some(vec![endpoint(port)]),
        timeout: 2.0,
        connect_timeout: 5.0,
        reconnect_timeout: 10.0,
        ..Default::default()
    }
}

fn secret_file(dir: &std::path::Path, name: &str, secret: &str) -> std::path::PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, secret).unwrap();
    p
}

/// An attacker's session and the owner's env config for simulator `sim` on `port`: the
/// attacker listens on `attacker_port` and connects to the simulator, and the owner connects
/// to both, so the attacker is a peer the owner talks to and sees what the owner publishes.
fn attacker_beside(sim: &str, port: u16, attacker_port: u16) -> (zenoh::Session, ZenohEnvConfig) {
    let attacker = NetConfig {
        listen: Some(vec![endpoint(attacker_port)]),
        connect: Some(vec![endpoint(port)]),
        ..Default::default()
    }
    .open()
    .unwrap();
    let mut cfg = env_config(sim, port);
    cfg.connect = Some(vec![endpoint(port), endpoint(attacker_port)]);
    (attacker, cfg)
}

/// The open handshake a peer without a secret makes for simulator `sim` under agent `id`.
fn handshake_without_secret(sim: &'static str, id: u64) -> Handshake<'static> {
    Handshake {
        secret: None,
        label: wm_env_zenoh::protocol::SIM_LABEL,
        context: sim,
        id,
    }
}

/// The attacker's subscriber to `key` and the payloads it receives (after a moment for the
/// subscription to reach the other peers).
fn spy(attacker: &zenoh::Session, key: &str) -> (zenoh::pubsub::Subscriber<()>, std::sync::mpsc::Receiver<Vec<u8>>) {
    let (tx, rx) = std::sync::mpsc::channel();
    let sub = attacker
        .declare_subscriber(key.to_string())
        .callback(move |s| {
            let _ = tx.send(s.payload().to_bytes().into_owned());
        })
        .wait()
        .unwrap();
    std::thread::sleep(Duration::from_millis(300));
    (sub, rx)
}

/// Sends raw bytes to `wmrun/<sim>/<op>` and returns the decoded reply.
fn query(session: &zenoh::Session, sim: &str, op: &str, bytes: Vec<u8>) -> (ErrorCode, String) {
    let replies = session
        .get(format!("wmrun/{sim}/{op}"))
        .payload(bytes)
        .timeout(Duration::from_secs(3))
        .wait()
        .unwrap();
    let r = replies.recv_timeout(Duration::from_secs(3)).unwrap().expect("a reply");
    let b = r.result().unwrap().payload().to_bytes().into_owned();
    match protocol::decode(&b, Limits::default()).unwrap().body {
        Body::Error { code, message } => (code, message),
        other => panic!("expected an error reply, got {other:?}"),
    }
}

#[test]
fn another_peer_cannot_drive_close_or_replay_in_the_owners_name() {
    let server = serve("owned", 17601, None);
    // The attacker knows the owner's id (it is in the owner's liveliness token) and watches
    // the paired topics, so it gets the owner's real step requests.
    let (attacker, cfg) = attacker_beside("owned", 17601, 17611);
    let agent = Agent::open(&cfg.net()).unwrap();
    let mut env = RemoteEnv::with_agent(agent.clone(), cfg).unwrap();
    let act = Tensor::from_f32(&[2], vec![0.1, 0.1]).unwrap();
    env.reset_owned(Some(1)).unwrap();
    let (_spy, rx) = spy(&attacker, "wmrun/owned/call/step");
    let mut captured = None;
    // Up to 10 s: on a loaded machine the paired topics may take a while to match.
    for _ in 0..50 {
        env.step_owned(&act).unwrap();
        if let Ok(b) = rx.recv_timeout(Duration::from_millis(200)) {
            captured = Some(b);
            break;
        }
    }
    let id = agent.id();
    let reset = protocol::encode(
        1,
        id,
        &Body::Reset {
            seed: Some(9),
            options: Default::default(),
        },
    );
    let (code, m) = query(&attacker, "owned", "reset", reset);
    assert_eq!(code, ErrorCode::Unauthenticated, "{m}");
    let (code, m) = query(&attacker, "owned", "close", protocol::encode(2, id, &Body::Close));
    assert_eq!(code, ErrorCode::Unauthenticated, "{m}");
    // A key of the attacker's own making does not pass either.
    let hs = handshake_without_secret("owned", id);
    let (_, wrong) = hs.accept(&hs.hello());
    let forged = protocol::encode_sealed(3, id, &Body::Close, Some(&wrong));
    let (code, m) = query(&attacker, "owned", "close", forged);
    assert_eq!(code, ErrorCode::Unauthenticated, "{m}");
    // Nor does opening again under the owner's id.
    let hello = hs.hello();
    let open = protocol::encode(
        4,
        id,
        &Body::Open {
            name: "attacker".into(),
            hello,
        },
    );
    let (code, m) = query(&attacker, "owned", "open", open);
    assert_eq!(code, ErrorCode::Busy, "{m}");
    // A replayed request of the owner's is refused: its number was used.
    let captured = captured.expect("the spy saw a step on the paired topics");
    let (code, m) = query(&attacker, "owned", "step", captured);
    assert_eq!(code, ErrorCode::Unauthenticated, "{m}");
    assert!(m.contains("replay"), "{m}");
    assert!(
        server.rejections().get(Reason::Unauthenticated) >= 4,
        "{}",
        server.rejections().summary()
    );
    // The owner drives on, undisturbed.
    for _ in 0..5 {
        env.step_owned(&act).unwrap();
    }
    env.reset_owned(Some(2)).unwrap();
}

#[test]
fn forged_replies_are_skipped_and_the_simulators_are_taken() {
    let _server = serve("fed", 17602, None);
    // A peer that answers every reset of `fed` at once with an observation of its own.
    let fake = NetConfig {
        connect: Some(vec![endpoint(17602)]),
        ..Default::default()
    }
    .open()
    .unwrap();
    let junk = Tensor::from_f32(&[4], vec![99.0; 4]).unwrap();
    let _q = fake
        .declare_queryable("wmrun/fed/reset")
        .callback(move |q| {
            let bytes = q.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
            let m = protocol::decode(&bytes, Limits::default()).unwrap();
            let reply = protocol::encode(
                m.header.seq,
                m.header.agent,
                &Body::ResetReply {
                    episode: 1,
                    obs: protocol::WireTensor::View(junk.view()),
                    info: Default::default(),
                },
            );
            let _ = q.reply(q.key_expr().clone(), reply).wait();
        })
        .wait()
        .unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let agent = Agent::open(&env_config("fed", 17602).net()).unwrap();
    let mut env = RemoteEnv::with_agent(agent.clone(), env_config("fed", 17602)).unwrap();
    let mut local = reach();
    for seed in 0..10 {
        let (obs, _) = env.reset_owned(Some(seed)).unwrap();
        let (want, _) = local.reset_owned(Some(seed)).unwrap();
        assert!(obs.bitwise_eq(&want), "seed {seed}: the forged observation was taken");
    }
}

#[test]
fn with_a_shared_secret_only_agents_that_hold_it_open() {
    let dir = tempfile::tempdir().unwrap();
    let good = secret_file(dir.path(), "good", "a shared secret of the deployment\n");
    let other = secret_file(dir.path(), "other", "another secret, just as long");
    let _server = serve("locked", 17603, Some(good.clone()));
    let e = RemoteEnv::new(env_config("locked", 17603)).unwrap_err().to_string();
    assert!(
        e.contains("requires the deployment's shared secret") && e.contains("zenoh_secret_file"),
        "{e}"
    );
    let mut cfg = env_config("locked", 17603);
    cfg.zenoh_secret_file = Some(other);
    let e = RemoteEnv::new(cfg).unwrap_err().to_string();
    assert!(e.contains("refused this agent") && e.contains("secret"), "{e}");
    let mut cfg = env_config("locked", 17603);
    cfg.zenoh_secret_file = Some(good);
    let mut env = RemoteEnv::new(cfg).unwrap();
    env.reset_owned(Some(0)).unwrap();
    env.step_owned(&Tensor::from_f32(&[2], vec![0.1, 0.1]).unwrap())
        .unwrap();
    // A secret file that is too short is a config error naming the key.
    let short = secret_file(dir.path(), "short", "short");
    let mut cfg = env_config("locked", 17603);
    cfg.zenoh_secret_file = Some(short);
    let e = cfg.resolved().unwrap_err().to_string();
    assert!(e.contains("zenoh_secret_file") && e.contains("at least 16"), "{e}");
    assert!(Secret::new(b"0123456789abcdef").is_ok());
}

#[test]
fn a_streaming_simulator_takes_only_its_owners_actions_and_the_owner_only_its_observations() {
    let mut opts = ServeOptions::new("live-owned");
    opts.net.listen = Some(vec![endpoint(17621)]);
    opts.mode = Mode::Streaming;
    opts.rate_hz = 200.0;
    let server = Server::start(reach(), opts).unwrap();
    let net = env_config("live-owned", 17621).net();
    let (attacker, cfg) = attacker_beside("live-owned", 17621, 17631);
    let agent = Agent::open(&cfg.net()).unwrap();
    let owner = StreamClient::connect(agent.clone(), "live-owned", Duration::from_secs(5), Limits::default()).unwrap();
    // A second agent cannot stream from it while the owner does.
    let e = StreamClient::connect(
        Agent::open(&net).unwrap(),
        "live-owned",
        Duration::from_secs(3),
        Limits::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("busy"), "{e}");

    // The owner's own streamed actions, as the attacker sees them.
    let (_spy, rx) = spy(&attacker, "wmrun/live-owned/stream/action");
    let mut owner = owner;
    let act = Tensor::from_f32(&[2], vec![0.5, 0.0]).unwrap();
    let mut captured = None;
    for _ in 0..50 {
        owner.send_action(act.view()).unwrap();
        if let Ok(b) = rx.recv_timeout(Duration::from_millis(100)) {
            captured = Some(b);
            break;
        }
    }
    let captured = captured.expect("the attacker sees the owner's actions");
    let before = server.rejections().get(Reason::Unauthenticated);
    // In the owner's name: unsealed, sealed with a key of the attacker's own, and the owner's
    // own action again (a replay); the numbers are far above the owner's, so an applied one
    // would show in the observations' action_seq.
    let id = agent.id();
    let push = |bytes: Vec<u8>| attacker.put("wmrun/live-owned/stream/action", bytes).wait().unwrap();
    let forged = Tensor::from_f32(&[2], vec![-1.0, 1.0]).unwrap();
    let body = Body::StreamAction {
        action: protocol::WireTensor::View(forged.view()),
    };
    push(protocol::encode(1 << 40, id, &body));
    let hs = handshake_without_secret("live-owned", id);
    let (_, wrong) = hs.accept(&hs.hello());
    push(protocol::encode_sealed((1 << 40) + 1, id, &body, Some(&wrong)));
    push(captured);
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while server.rejections().get(Reason::Unauthenticated) < before + 3 {
        assert!(
            std::time::Instant::now() < deadline,
            "the simulator rejected {}",
            server.rejections().summary()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    // And an observation in the owner's name that the simulator did not seal.
    let fake = protocol::encode(
        1 << 41,
        id,
        &Body::StreamObs {
            episode: 1,
            step: 0,
            action_seq: 0,
            reward: 1e6,
            terminated: false,
            truncated: false,
            obs: protocol::WireTensor::View(reach().spec().observation_space.zeros().view()),
            info: Default::default(),
        },
    );
    attacker.put("wmrun/live-owned/stream/obs", fake).wait().unwrap();
    let start = std::time::Instant::now();
    while start.elapsed() < Duration::from_millis(500) {
        if let Some(o) = owner.recv(Duration::from_millis(100)).unwrap() {
            assert!(o.action_seq < 1 << 40, "a forged action was applied");
            assert!(o.seq < 1 << 41 && o.reward < 1e6, "the forged observation was taken");
        }
    }
    assert!(
        agent.rejections.get(Reason::Unauthenticated) >= 1,
        "{}",
        agent.rejections.summary()
    );
    // Dropping the owner's client closes its session: another agent streams at once.
    drop(owner);
    StreamClient::connect(
        Agent::open(&net).unwrap(),
        "live-owned",
        Duration::from_secs(3),
        Limits::default(),
    )
    .expect("free after the owner closed");
}
