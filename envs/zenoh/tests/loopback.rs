//! The zenoh env and server talking over loopback TCP inside one process: conformance, the
//! busy rule, bad input, a lost and restarted simulator, patterns and streaming mode.
//! Every test uses its own ports, and every wait has a timeout.

use std::time::{Duration, Instant};
use wm_core::check::{EnvCheckOptions, check_env};
use wm_core::plugin::Json;
use wm_core::{Env, EnvExt, EnvGuard, Tensor};
use wm_env_zenoh::protocol::{self, Body, ErrorCode, Limits, Mode, Reason};
use wm_env_zenoh::{Agent, NetConfig, RemoteEnv, ServeOptions, Server, StreamClient, ZenohEnvConfig};
use zenoh::Wait;

fn endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

fn reach(config: Json) -> Box<dyn Env> {
    let p = wm_env_reach::PLUGINS.iter().find(|p| p.name == "reach").unwrap();
    match p.factory {
        wm_core::Factory::Env(f) => f(&config).unwrap(),
        _ => unreachable!(),
    }
}

fn serve(name: &str, port: u16, mode: Mode) -> Server {
    let mut opts = ServeOptions::new(name);
    opts.net.listen = Some(vec![endpoint(port)]);
    opts.mode = mode;
    opts.rate_hz = 200.0;
    opts.seed = Some(0);
    Server::start(reach(serde_json::json!({"max_steps": 40})), opts).unwrap()
}

fn env_config(id: &str, ports: &[u16]) -> ZenohEnvConfig {
    ZenohEnvConfig {
        id: id.into(),
        connect: Some(ports.iter().map(|p| endpoint(*p)).collect()),
        timeout: 2.0,
        connect_timeout: 5.0,
        reconnect_timeout: 10.0,
        ..Default::default()
    }
}

fn net(ports: &[u16]) -> NetConfig {
    env_config("x", ports).net()
}

#[test]
fn a_served_env_passes_the_conformance_suite_over_zenoh() {
    let server = serve("conf", 17401, Mode::Lockstep);
    let cfg = env_config("conf", &[17401]);
    let report = check_env(
        "zenoh:conf",
        &mut || Ok(Box::new(RemoteEnv::new(cfg.clone())?) as Box<dyn Env>),
        &EnvCheckOptions::default(),
    );
    assert!(report.passed(), "{report}");
    // It is the same env: the same seed and actions give the same episode as in-process.
    let mut remote = RemoteEnv::new(cfg).unwrap();
    let mut local = reach(serde_json::json!({"max_steps": 40}));
    let (a, _) = remote.reset_owned(Some(5)).unwrap();
    let (b, _) = local.reset_owned(Some(5)).unwrap();
    assert!(a.bitwise_eq(&b));
    let act = Tensor::from_f32(&[2], vec![0.3, -0.7]).unwrap();
    for _ in 0..10 {
        let (a, ta) = remote.step_owned(&act).unwrap();
        let (b, tb) = local.step_owned(&act).unwrap();
        assert!(a.bitwise_eq(&b) && ta.reward.to_bits() == tb.reward.to_bits());
    }
    // The steps went on paired topics (the simulator offers them).
    assert!(server.topic_requests() >= 10, "{}", server.topic_requests());
}

#[test]
fn a_simulator_without_paired_topics_is_queried_and_bad_publications_are_counted() {
    // Queries only (as a simulator that does not set `topics`): the same episode.
    let mut opts = ServeOptions::new("plain");
    opts.net.listen = Some(vec![endpoint(17420)]);
    opts.topics = false;
    let plain = Server::start(reach(serde_json::json!({"max_steps": 40})), opts).unwrap();
    let topics = serve("topics", 17421, Mode::Lockstep);
    let act = Tensor::from_f32(&[2], vec![0.5, 0.1]).unwrap();
    let mut a = RemoteEnv::new(env_config("plain", &[17420])).unwrap();
    let mut b = RemoteEnv::new(env_config("topics", &[17421])).unwrap();
    let (oa, _) = a.reset_owned(Some(3)).unwrap();
    let (ob, _) = b.reset_owned(Some(3)).unwrap();
    assert!(oa.bitwise_eq(&ob));
    for _ in 0..5 {
        let (oa, ta) = a.step_owned(&act).unwrap();
        let (ob, tb) = b.step_owned(&act).unwrap();
        assert!(oa.bitwise_eq(&ob) && ta.reward.to_bits() == tb.reward.to_bits());
    }
    assert_eq!(plain.topic_requests(), 0);
    assert!(topics.topic_requests() >= 5);

    // Publications that do not decode: answered on the sender's answer key when the header
    // names an agent, dropped when it cannot; counted either way; serving goes on.
    let raw = Agent::open(&net(&[17421])).unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    let _answers = raw
        .session()
        .declare_subscriber("wmrun/topics/answer/0000000000000007")
        .callback(move |s| {
            let _ = tx.send(s.payload().to_bytes().into_owned());
        })
        .wait()
        .unwrap();
    let publisher = raw
        .session()
        .declare_publisher("wmrun/topics/call/step")
        .wait()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(5);
    while !publisher.matching_status().wait().unwrap().matching() {
        assert!(
            Instant::now() < deadline,
            "the simulator's call subscriber never matched"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let before = topics.rejections().get(Reason::Malformed) + topics.rejections().get(Reason::Truncated);
    publisher.put(b"hi".to_vec()).wait().unwrap();
    let step = protocol::encode(
        1,
        7,
        &Body::Step {
            episode: 1,
            action: protocol::WireTensor::View(act.view()),
        },
    );
    publisher.put(step[..step.len() - 3].to_vec()).wait().unwrap();
    let reply = rx.recv_timeout(Duration::from_secs(5)).expect("an answer to agent 7");
    match protocol::decode(&reply, Limits::default()).unwrap().body {
        Body::Error { code, message } => {
            assert_eq!(code, ErrorCode::Malformed, "{message}");
            assert!(message.contains("truncated"), "{message}");
        }
        other => panic!("expected an error, got {other:?}"),
    }
    let after = topics.rejections().get(Reason::Malformed) + topics.rejections().get(Reason::Truncated);
    assert_eq!(after - before, 2, "{}", topics.rejections().summary());
    let (o, _) = b.step_owned(&act).unwrap();
    assert_eq!(o.shape(), oa.shape());
}

#[test]
fn a_second_agent_on_a_busy_simulator_is_told_so() {
    let _server = serve("busy", 17402, Mode::Lockstep);
    let cfg = env_config("busy", &[17402]);
    let mut first = RemoteEnv::with_agent(Agent::open(&cfg.net()).unwrap(), cfg.clone()).unwrap();
    first.reset_owned(Some(0)).unwrap();
    let other = Agent::open(&cfg.net()).unwrap();
    let e = RemoteEnv::with_agent(other.clone(), cfg.clone())
        .unwrap_err()
        .to_string();
    assert!(e.contains("busy") && e.contains("one agent at a time"), "{e}");
    first.close().unwrap();
    let mut second = RemoteEnv::with_agent(other, cfg).unwrap();
    second.reset_owned(Some(0)).unwrap();
}

#[test]
fn an_agent_whose_process_ended_frees_the_simulator() {
    let _server = serve("gone", 17403, Mode::Lockstep);
    let cfg = env_config("gone", &[17403]);
    let a = Agent::open(&cfg.net()).unwrap();
    let mut env = RemoteEnv::with_agent(a.clone(), cfg.clone()).unwrap();
    env.reset_owned(Some(0)).unwrap();
    // The agent's session closes without a close request (as when its process is killed):
    // its liveliness token goes, and the simulator is free again.
    std::mem::forget(env);
    a.session().close().wait().unwrap();
    let b = Agent::open(&cfg.net()).unwrap();
    let start = Instant::now();
    loop {
        match RemoteEnv::with_agent(b.clone(), cfg.clone()) {
            Ok(_) => break,
            Err(e) if start.elapsed() < Duration::from_secs(5) => assert!(e.to_string().contains("busy"), "{e}"),
            Err(e) => panic!("still busy after the owner left: {e}"),
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn bad_requests_are_answered_rejected_and_counted() {
    let server = serve("bad", 17404, Mode::Lockstep);
    let agent = Agent::open(&net(&[17404])).unwrap();
    let send = |op: &str, bytes: Vec<u8>| -> (ErrorCode, String) {
        let deadline = Instant::now() + Duration::from_secs(5);
        loop {
            let replies = agent
                .session()
                .get(format!("wmrun/bad/{op}"))
                .payload(bytes.clone())
                .timeout(Duration::from_secs(2))
                .wait()
                .unwrap();
            if let Ok(r) = replies.recv_timeout(Duration::from_secs(2))
                && let Some(r) = r
            {
                let b = r.result().unwrap().payload().to_bytes().into_owned();
                match protocol::decode(&b, Limits::default()).unwrap().body {
                    Body::Error { code, message } => return (code, message),
                    other => panic!("expected an error, got {other:?}"),
                }
            }
            assert!(Instant::now() < deadline, "the simulator never answered");
            std::thread::sleep(Duration::from_millis(100));
        }
    };
    let act = Tensor::from_f32(&[2], vec![0.0, 0.0]).unwrap();
    let step = protocol::encode(
        1,
        7,
        &Body::Step {
            episode: 1,
            action: protocol::WireTensor::View(act.view()),
        },
    );
    let (code, m) = send("step", step[..step.len() - 3].to_vec());
    assert_eq!(code, ErrorCode::Malformed, "{m}");
    assert!(m.contains("truncated"), "{m}");
    let (code, m) = send("step", b"hello, simulator".to_vec());
    assert!(code == ErrorCode::Malformed && m.contains("magic"), "{m}");
    let other = protocol::VERSION + 1;
    let v = protocol::encode_with_version(other, 1, 7, &Body::SpecRequest, None);
    let (code, m) = send("spec", v);
    assert!(
        code == ErrorCode::Version && m.contains(&format!("version {other}")),
        "{m}"
    );
    let (code, m) = send("reset", protocol::encode(1, 7, &Body::SpecRequest));
    assert_eq!(code, ErrorCode::Malformed, "{m}");
    let (code, m) = send("step", step.clone());
    assert_eq!(code, ErrorCode::NotOpen, "{m}");
    let r = server.rejections();
    assert_eq!(
        (
            r.get(Reason::Truncated),
            r.get(Reason::Malformed),
            r.get(Reason::Version),
            r.get(Reason::Unexpected)
        ),
        (1, 1, 1, 1),
        "{}",
        r.summary()
    );
    // Still serving.
    let mut env = RemoteEnv::new(env_config("bad", &[17404])).unwrap();
    env.reset_owned(Some(1)).unwrap();
    env.step_owned(&act).unwrap();
}

#[test]
fn garbage_replies_are_rejected_and_counted_not_fatal() {
    // A fake simulator that answers every request with junk.
    let fake = NetConfig {
        listen: Some(vec![endpoint(17405)]),
        ..Default::default()
    }
    .open()
    .unwrap();
    let _q = fake
        .declare_queryable("wmrun/junk/*")
        .callback(|q| {
            let junk = [&b"WMZN"[..], &protocol::VERSION.to_le_bytes(), &[2, 0], b"garbage"].concat();
            let _ = q.reply(q.key_expr().clone(), junk).wait();
        })
        .wait()
        .unwrap();
    let mut cfg = env_config("junk", &[17405]);
    cfg.connect_timeout = 1.0;
    let agent = Agent::open(&cfg.net()).unwrap();
    let e = RemoteEnv::with_agent(agent.clone(), cfg).unwrap_err().to_string();
    assert!(e.contains("did not answer") && e.contains("truncated"), "{e}");
    assert!(
        agent.rejections.get(Reason::Truncated) >= 1,
        "{}",
        agent.rejections.summary()
    );
}

#[test]
fn a_lost_simulator_truncates_the_episode_and_a_restarted_one_is_used_again() {
    let server = serve("phoenix", 17406, Mode::Lockstep);
    let mut env =
        EnvGuard::new(Box::new(RemoteEnv::new(env_config("phoenix", &[17406])).unwrap()) as Box<dyn Env>).unwrap();
    let act = Tensor::from_f32(&[2], vec![0.1, 0.1]).unwrap();
    let (first, _) = env.reset_owned(Some(3)).unwrap();
    let (before, t) = env.step_owned(&act).unwrap();
    assert!(!t.truncated);
    drop(server);
    let start = Instant::now();
    let (after, t) = env.step_owned(&act).unwrap();
    assert!(
        start.elapsed() < Duration::from_secs(3),
        "noticed after {:?}",
        start.elapsed()
    );
    assert!(t.truncated && !t.terminated, "{t:?}");
    assert_eq!(t.info.get("zenoh_lost").and_then(|v| v.as_str()), Some("phoenix"));
    assert!(after.bitwise_eq(&before), "the last observation is repeated");
    // It comes back on the same endpoint; reset waits for it and carries on.
    let restarter = std::thread::spawn(|| {
        std::thread::sleep(Duration::from_millis(700));
        serve("phoenix", 17406, Mode::Lockstep)
    });
    let (again, _) = env.reset_owned(Some(3)).unwrap();
    assert!(
        again.bitwise_eq(&first),
        "the restarted simulator gives the same seeded episode"
    );
    env.step_owned(&act).unwrap();
    drop(restarter.join().unwrap());
}

#[test]
fn a_pattern_spreads_envs_over_free_simulators() {
    let _a = serve("pat-0", 17407, Mode::Lockstep);
    let _b = serve("pat-1", 17408, Mode::Lockstep);
    let _other = serve("other", 17409, Mode::Lockstep);
    let mut cfg = env_config("pat-*", &[17407, 17408, 17409]);
    cfg.connect_timeout = 1.0;
    let start = Instant::now();
    let live = loop {
        let l = wm_env_zenoh::list_sims(&cfg, Duration::from_secs(1)).unwrap();
        if l.len() == 2 || start.elapsed() > Duration::from_secs(5) {
            break l;
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_eq!(live, vec!["pat-0".to_string(), "pat-1".to_string()]);
    let e0 = RemoteEnv::new(cfg.clone()).unwrap();
    let e1 = RemoteEnv::new(cfg.clone()).unwrap();
    let mut got = vec![e0.sim().unwrap().to_string(), e1.sim().unwrap().to_string()];
    got.sort();
    assert_eq!(got, live);
    let e = RemoteEnv::new(cfg.clone()).unwrap_err().to_string();
    assert!(
        e.contains("no free simulator matching `pat-*`") && e.contains("another env of this process"),
        "{e}"
    );
    // A vector env over both.
    let mut venv = wm_core::VecEnv::new(vec![Box::new(e0), Box::new(e1)], 2).unwrap();
    venv.reset(Some(0)).unwrap();
    let actions = Tensor::from_f32(&[2, 2], vec![0.5, 0.5, -0.5, -0.5]).unwrap();
    for _ in 0..50 {
        venv.step(actions.view()).unwrap();
    }
}

#[test]
fn envs_of_one_agent_sharing_a_simulator_get_a_clear_error() {
    let _s = serve("shared", 17410, Mode::Lockstep);
    let cfg = env_config("shared", &[17410]);
    let mut a = RemoteEnv::new(cfg.clone()).unwrap();
    let mut b = RemoteEnv::new(cfg).unwrap();
    a.reset_owned(Some(0)).unwrap();
    b.reset_owned(Some(0)).unwrap();
    let act = Tensor::from_f32(&[2], vec![0.0, 0.0]).unwrap();
    let e = a.step_owned(&act).unwrap_err().to_string();
    assert!(e.contains("share") && e.contains("zenoh:shared-*"), "{e}");
    b.step_owned(&act).unwrap();
}

#[test]
fn streaming_mode_publishes_at_its_rate_and_applies_the_latest_action() {
    let _s = serve("live", 17411, Mode::Streaming);
    let agent = Agent::open(&net(&[17411])).unwrap();
    let mut client = StreamClient::connect(agent, "live", Duration::from_secs(5), Limits::default()).unwrap();
    assert_eq!(client.rate_hz(), Some(200.0));
    // Before any action the simulator republishes the first observation.
    let o = client.recv(Duration::from_secs(3)).unwrap().expect("an observation");
    assert_eq!((o.step, o.action_seq), (0, 0));
    let act = Tensor::from_f32(&[2], vec![1.0, 0.0]).unwrap();
    let seq = client.send_action(act.view()).unwrap();
    let deadline = Instant::now() + Duration::from_secs(5);
    let mut seen = Vec::new();
    while seen.len() < 20 {
        assert!(
            Instant::now() < deadline,
            "saw only {} stepped observations",
            seen.len()
        );
        if let Some(o) = client.recv(Duration::from_secs(1)).unwrap()
            && o.action_seq == seq
        {
            seen.push(o);
        }
    }
    let start = Instant::now();
    let mut n = 0;
    while start.elapsed() < Duration::from_millis(500) {
        if client.recv(Duration::from_millis(100)).unwrap().is_some() {
            n += 1;
        }
    }
    // About 100 observations in half a second at 200 Hz (loose bounds for a loaded machine).
    assert!((40..=130).contains(&n), "{n} observations in 0.5 s at 200 Hz");
    assert!(seen.windows(2).all(|w| w[1].seq > w[0].seq));
    assert!(seen.iter().any(|o| o.step > 0));
    let bad = Tensor::from_f32(&[3], vec![0.0; 3]).unwrap();
    assert!(client.send_action(bad.view()).is_err());
}

#[test]
fn a_simulator_of_another_protocol_version_is_refused_at_once() {
    let fake = NetConfig {
        listen: Some(vec![endpoint(17412)]),
        ..Default::default()
    }
    .open()
    .unwrap();
    let _q = fake
        .declare_queryable("wmrun/future/*")
        .callback(|q| {
            let bytes = q.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
            let m = protocol::decode(&bytes, Limits::default()).unwrap();
            let reply =
                protocol::encode_with_version(protocol::VERSION + 1, m.header.seq, m.header.agent, &Body::Ok, None);
            let _ = q.reply(q.key_expr().clone(), reply).wait();
        })
        .wait()
        .unwrap();
    let mut cfg = env_config("future", &[17412]);
    cfg.connect_timeout = 30.0;
    let start = Instant::now();
    let e = RemoteEnv::new(cfg).unwrap_err().to_string();
    let (theirs, ours) = (protocol::VERSION + 1, protocol::VERSION);
    assert!(
        e.contains(&format!("version {theirs}")) && e.contains(&format!("version {ours}")),
        "{e}"
    );
    assert!(start.elapsed() < Duration::from_secs(10), "took {:?}", start.elapsed());
}

/// A rogue simulator `name` on `port`: it opens sessions as the protocol says (no secret),
/// answers the spec request with `spec`, a reset with `reset` (sealed), and anything else with
/// `Ok` (sealed).
fn rogue(name: &str, port: u16, spec: wm_core::EnvSpec, reset: Body<'static>) -> zenoh::Session {
    let fake = NetConfig {
        listen: Some(vec![endpoint(port)]),
        ..Default::default()
    }
    .open()
    .unwrap();
    let keys = std::sync::Mutex::new(None);
    let name2 = name.to_string();
    fake.declare_queryable(format!("wmrun/{name}/*"))
        .callback(move |q| {
            let bytes = q.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
            let m = protocol::decode(&bytes, Limits::default()).unwrap();
            let (seq, agent) = (m.header.seq, m.header.agent);
            let hs = wm_zenoh::auth::Handshake {
                secret: None,
                label: wm_env_zenoh::protocol::SIM_LABEL,
                context: &name2,
                id: agent,
            };
            let reply = match m.body {
                Body::Open { hello, .. } => {
                    let (accept, key) = hs.accept(&hello);
                    *keys.lock().unwrap() = Some(key);
                    protocol::encode(seq, agent, &Body::Opened { accept })
                }
                Body::SpecRequest => protocol::encode(
                    m.header.seq,
                    m.header.agent,
                    &Body::Spec(Box::new(protocol::SimInfo {
                        protocol: protocol::VERSION,
                        mode: Mode::Lockstep,
                        rate_hz: None,
                        topics: false,
                        secret: false,
                        spec: spec.clone(),
                    })),
                ),
                Body::Reset { .. } => protocol::encode_sealed(seq, agent, &reset, keys.lock().unwrap().as_ref()),
                _ => protocol::encode_sealed(seq, agent, &Body::Ok, keys.lock().unwrap().as_ref()),
            };
            let _ = q.reply(q.key_expr().clone(), reply).wait();
        })
        .background()
        .wait()
        .unwrap();
    fake
}

#[test]
fn a_simulator_that_answers_a_reset_as_stale_is_an_error_not_a_crash() {
    // A reset starts the episode, so a conforming simulator never calls it stale.
    let spec = reach(serde_json::json!({})).spec();
    let stale = Body::Error {
        code: ErrorCode::Stale,
        message: "stale".into(),
    };
    let _sim = rogue("rogue", 17413, spec, stale);
    let mut env = RemoteEnv::new(env_config("rogue", &[17413])).unwrap();
    let mut obs = Tensor::zeros(wm_core::DType::F32, &[4]);
    let e = env
        .reset(Some(0), &Default::default(), obs.view_mut())
        .unwrap_err()
        .to_string();
    assert!(e.contains("rogue") && e.contains("stale") && e.contains("reset"), "{e}");
}

#[test]
fn a_simulator_declaring_huge_observations_is_refused_before_allocating() {
    let mut spec = reach(serde_json::json!({})).spec();
    for (port, shape, render) in [
        (17414, vec![1 << 20, 1 << 20, 3], None),
        (17415, vec![usize::MAX / 2, 4], None),
        (17416, vec![4], Some([1 << 30, 1 << 30])),
    ] {
        spec.observation_space = wm_core::Space::uniform_box(&shape, wm_core::DType::U8, 0.0, 255.0);
        spec.render_size = render;
        let name = format!("huge{port}");
        let _sim = rogue(&name, port, spec.clone(), Body::Ok);
        let e = RemoteEnv::new(env_config(&name, &[port])).err().unwrap().to_string();
        assert!(e.contains(&name) && e.contains("max_message_bytes"), "{e}");
    }
}
