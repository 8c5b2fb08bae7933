//! Hostile peers (issue 19), the learner's side: another process on the zenoh network must
//! not join a learner or act for a joined worker, a worker takes commands only from the
//! learner it joined, and with a shared secret a worker without it gets nowhere. Each test
//! uses its own ports.

use std::time::Duration;
use wm_workers::{self as learn, Learner, Msg, Next, Weights, WorkerLink};
use wm_zenoh::NetConfig;
use wm_zenoh::auth::Handshake;
use wm_zenoh::wire::Reason;
use zenoh::Wait;

fn endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

fn secret_file(dir: &std::path::Path, name: &str, secret: &str) -> std::path::PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, secret).unwrap();
    p
}

fn learner_net(port: u16, secret: Option<std::path::PathBuf>) -> NetConfig {
    NetConfig {
        listen: Some(vec![endpoint(port)]),
        secret_file: secret,
        ..Default::default()
    }
}

fn worker_net(port: u16, secret: Option<std::path::PathBuf>) -> NetConfig {
    NetConfig {
        connect: Some(vec![endpoint(port)]),
        secret_file: secret,
        ..Default::default()
    }
}

fn weights(version: u64) -> Weights {
    Weights {
        version,
        world_model_version: 0,
        seed: 1,
        frames: false,
        latents: false,
        files: vec![("policy.safetensors".into(), vec![version as u8; 8])],
    }
}

#[test]
fn with_a_shared_secret_only_workers_that_hold_it_join() {
    let dir = tempfile::tempdir().unwrap();
    let good = secret_file(dir.path(), "good", "a shared secret of the deployment");
    let other = secret_file(dir.path(), "other", "another secret, just as long");
    let _learner = Learner::start(&learner_net(17604, Some(good.clone())), "sl", 1, "[run]\n".into(), 5).unwrap();
    let t = Duration::from_secs(5);
    for bad in [None, Some(other)] {
        let e = WorkerLink::join(&worker_net(17604, bad), "sl", "w", t)
            .unwrap_err()
            .to_string();
        assert!(e.contains("refused this worker") && e.contains("secret"), "{e}");
    }
    let (_link, welcome) = WorkerLink::join(&worker_net(17604, Some(good)), "sl", "w", t).unwrap();
    assert_eq!((welcome.index, welcome.seed_base), (0, 5));
}

#[test]
fn another_peer_cannot_act_for_a_joined_worker_and_a_worker_takes_only_its_learner() {
    let learner = Learner::start(&learner_net(17605, None), "wl", 2, "[run]\n".into(), 5).unwrap();
    let t = Duration::from_secs(5);
    let (link, welcome) = WorkerLink::join(&worker_net(17605, None), "wl", "real", t).unwrap();
    let attacker = worker_net(17605, None).open().unwrap();
    let ask = |op: &str, msg: &Msg| -> Msg {
        let replies = attacker
            .get(learn::learn_key("wl", op))
            .payload(learn::encode(msg))
            .timeout(t)
            .wait()
            .unwrap();
        let r = replies.recv_timeout(t).unwrap().expect("a reply");
        learn::decode(&r.result().unwrap().payload().to_bytes()).unwrap()
    };
    // In the worker's name, unsealed: refused.
    let m = ask(
        "weights",
        &Msg::WeightsRequest {
            worker: link.id(),
            have_version: 0,
            have_world_model: u64::MAX,
        },
    );
    assert!(
        matches!(&m, Msg::Refused { message } if message.contains("session")),
        "{m:?}"
    );
    let m = ask(
        "rollout",
        &Msg::Rollout {
            worker: link.id(),
            index: welcome.index,
            version: 1,
            dict: Default::default(),
        },
    );
    assert!(matches!(&m, Msg::Refused { .. }), "{m:?}");
    // Joining under the worker's id: refused, its index stays its own.
    let hs = Handshake {
        secret: None,
        label: learn::LEARN_LABEL,
        context: "wl",
        id: link.id(),
    };
    let m = ask(
        "join",
        &Msg::Join {
            worker: link.id(),
            name: "attacker".into(),
            hello: hs.hello(),
        },
    );
    assert!(
        matches!(&m, Msg::Refused { message } if message.contains("holds an index")),
        "{m:?}"
    );
    assert!(learner.rejections().get(Reason::Unauthenticated) >= 3);
    // A peer answering weights requests in the learner's name, at once, with its own files.
    let _q = attacker
        .declare_queryable(learn::learn_key("wl", "weights"))
        .callback(|q| {
            let fake = learn::encode(&Msg::Weights(weights(99)));
            let _ = q.reply(q.key_expr().clone(), fake).wait();
        })
        .wait()
        .unwrap();
    std::thread::sleep(Duration::from_millis(300));
    for v in 1..=5 {
        learner.publish(weights(v)).unwrap();
        match link.next_weights(v - 1, None).unwrap() {
            Next::Weights(w) => assert_eq!(w, weights(v), "the worker took a forged reply"),
            Next::Stop(m) => panic!("stopped: {m}"),
        }
    }
}
