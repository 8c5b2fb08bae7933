//! zenoh's own TLS and access control (issue 19), with the configs of `examples/zenoh-tls` as
//! they are (only their certificate directory and port are changed) and certificates made by
//! its `make-certs.sh`: the agent with the certificate the simulator's access control names
//! drives; a peer with another certificate of the same authority, a peer without a
//! certificate and a peer over plain TCP do not get a simulator.

use std::path::{Path, PathBuf};
use std::process::Command;
use wm_core::{EnvExt, Tensor};
use wm_env_zenoh::protocol::Mode;
use wm_env_zenoh::{RemoteEnv, ServeOptions, Server, ZenohEnvConfig};

const PORT: u16 = 17701;

fn example_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/zenoh-tls")
}

/// The example's config `name`, its certificates in `certs` and its port [`PORT`], written
/// into `dir` as `out`; `edit` changes its text further.
fn config(dir: &Path, name: &str, out: &str, edit: impl Fn(String) -> String) -> PathBuf {
    let text = std::fs::read_to_string(example_dir().join(name)).unwrap();
    let certs = format!("{}/", dir.join("certs").display());
    let text = edit(text.replace("certs/", &certs).replace(":7447", &format!(":{PORT}")));
    let path = dir.join(out);
    std::fs::write(&path, text).unwrap();
    path
}

fn env_config(id: &str, zenoh_config: PathBuf) -> ZenohEnvConfig {
    ZenohEnvConfig {
        id: id.into(),
        zenoh_config: Some(zenoh_config),
        timeout: 2.0,
        connect_timeout: 4.0,
        reconnect_timeout: 8.0,
        ..Default::default()
    }
}

fn reach() -> Box<dyn wm_core::Env> {
    let p = wm_env_reach::PLUGINS.iter().find(|p| p.name == "reach").unwrap();
    match p.factory {
        wm_core::Factory::Env(f) => f(&serde_json::json!({"max_steps": 40})).unwrap(),
        _ => unreachable!(),
    }
}

#[test]
fn only_the_certificate_the_access_control_names_gets_the_simulator() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let status = Command::new("bash")
        .arg(example_dir().join("make-certs.sh"))
        .arg(dir.join("certs"))
        .args(["agent", "intruder"])
        .status()
        .expect("bash runs make-certs.sh (it needs openssl)");
    assert!(status.success(), "make-certs.sh failed");

    let mut opts = ServeOptions::new("tls-sim");
    opts.net.zenoh_config = Some(config(dir, "simulator.json5", "simulator.json5", |t| t));
    opts.mode = Mode::Lockstep;
    let _server = Server::start(reach(), opts).unwrap();

    // The agent the access control names: it opens the simulator and drives it.
    let agent = config(dir, "agent.json5", "agent.json5", |t| t);
    let mut env = RemoteEnv::new(env_config("tls-sim", agent)).expect("the named agent gets in");
    let (obs, _) = env.reset_owned(Some(3)).unwrap();
    let (want, _) = reach().reset_owned(Some(3)).unwrap();
    assert!(obs.bitwise_eq(&want), "the simulator's first observation");
    let act = Tensor::from_f32(&[2], vec![0.1, -0.1]).unwrap();
    for _ in 0..5 {
        env.step_owned(&act).unwrap();
    }
    drop(env);

    // A certificate of the same authority with another name: TLS lets it connect, the
    // access control lets it do nothing.
    let intruder = config(dir, "agent.json5", "intruder.json5", |t| {
        t.replace("/agent", "/intruder")
    });
    let e = RemoteEnv::new(env_config("tls-sim", intruder)).expect_err("the intruder is kept out");
    assert!(e.to_string().contains("tls-sim"), "{e}");

    // No certificate at all: mutual TLS refuses the link.
    let anonymous = config(dir, "agent.json5", "anonymous.json5", |t| {
        let mtls = ["enable_mtls", "connect_certificate", "connect_private_key"];
        t.lines()
            .filter(|l| !mtls.iter().any(|k| l.contains(k)))
            .collect::<Vec<_>>()
            .join("\n")
    });
    let e = RemoteEnv::new(env_config("tls-sim", anonymous)).expect_err("a peer without a certificate is kept out");
    assert!(e.to_string().contains("tls-sim"), "{e}");

    // Plain TCP to the same port: nothing listens for it.
    let tcp = ZenohEnvConfig {
        connect: Some(vec![format!("tcp/127.0.0.1:{PORT}")]),
        zenoh_config: None,
        ..env_config("tls-sim", dir.join("unused"))
    };
    let e = RemoteEnv::new(tcp).expect_err("plain TCP is kept out");
    assert!(e.to_string().contains("tls-sim"), "{e}");

    // And the named agent still gets in after them.
    let agent = dir.join("agent.json5");
    let mut env = RemoteEnv::new(env_config("tls-sim", agent)).expect("the named agent gets in again");
    env.reset_owned(Some(4)).unwrap();
}
