//! Raw zenoh round trips (no env, no codec): a 64-byte request and a 27.7 kB reply, the size of
//! a 96x96x3 observation message, with the transport settings wmrun uses. Server in a child
//! process. `cargo run --release -p wm-env-zenoh --example rtt -- [get|querier|pubsub] [spin]
//! [lowlatency]`.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use wm_env_zenoh::NetConfig;
use zenoh::Wait;

const PORT: u16 = 17810;
const REPLY: usize = 27_700;

fn session(listen: bool, lowlatency: bool) -> zenoh::Session {
    let ep = vec![format!("tcp/127.0.0.1:{PORT}")];
    let net = NetConfig {
        zenoh_config: None,
        listen: listen.then(|| ep.clone()),
        connect: (!listen).then_some(ep),
    };
    let mut c = net.to_zenoh().unwrap();
    if lowlatency {
        c.insert_json5("transport/unicast/lowlatency", "true").unwrap();
        c.insert_json5("transport/unicast/qos/enabled", "false").unwrap();
    }
    zenoh::open(c).wait().unwrap()
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let has = |s: &str| args.iter().any(|a| a == s);
    let low = has("lowlatency");
    if has("server") {
        let s = session(true, low);
        let out = vec![7u8; REPLY];
        let o2 = out.clone();
        let _q = s
            .declare_queryable("rtt/q")
            .callback(move |q| {
                let _ = q.reply(q.key_expr().clone(), o2.clone()).wait();
            })
            .wait()
            .unwrap();
        let publisher = s.declare_publisher("rtt/rep").express(true).wait().unwrap();
        let _sub = s
            .declare_subscriber("rtt/req")
            .callback(move |_| {
                let _ = publisher.put(out.clone()).wait();
            })
            .wait()
            .unwrap();
        println!("ready");
        std::thread::sleep(Duration::from_secs(120));
        return;
    }
    let exe = std::env::current_exe().unwrap();
    let mut child = Command::new(exe)
        .arg("server")
        .args(low.then_some("lowlatency"))
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufRead::read_line(&mut std::io::BufReader::new(child.stdout.take().unwrap()), &mut line).unwrap();
    let s = session(false, low);
    std::thread::sleep(Duration::from_millis(500));
    let spin = has("spin");
    let n = 5000;
    let mut times = Vec::with_capacity(n);
    let mode = ["get", "querier", "pubsub"]
        .into_iter()
        .find(|m| has(m))
        .unwrap_or("get");
    let querier = s
        .declare_querier("rtt/q")
        .consolidation(zenoh::query::ConsolidationMode::None)
        .express(true)
        .wait()
        .unwrap();
    let sub = s.declare_subscriber("rtt/rep").wait().unwrap();
    let publisher = s.declare_publisher("rtt/req").express(true).wait().unwrap();
    for i in 0..n + 200 {
        let t = Instant::now();
        let got = match mode {
            "get" | "querier" => {
                let rx = if mode == "get" {
                    s.get("rtt/q")
                        .payload(vec![1u8; 64])
                        .consolidation(zenoh::query::ConsolidationMode::None)
                        .express(true)
                        .wait()
                        .unwrap()
                } else {
                    querier.get().payload(vec![1u8; 64]).wait().unwrap()
                };
                if spin {
                    loop {
                        if let Some(r) = rx.try_recv().unwrap() {
                            break r.result().unwrap().payload().len();
                        }
                        std::hint::spin_loop();
                    }
                } else {
                    rx.recv().unwrap().result().unwrap().payload().len()
                }
            }
            _ => {
                publisher.put(vec![1u8; 64]).wait().unwrap();
                if spin {
                    loop {
                        if let Some(r) = sub.try_recv().unwrap() {
                            break r.payload().len();
                        }
                        std::hint::spin_loop();
                    }
                } else {
                    sub.recv().unwrap().payload().len()
                }
            }
        };
        assert_eq!(got, REPLY);
        if i >= 200 {
            times.push(t.elapsed().as_secs_f64() * 1e6);
        }
    }
    times.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let mean: f64 = times.iter().sum::<f64>() / n as f64;
    println!(
        "{mode}{}{}: mean {mean:.1} us, p50 {:.1} us, p99 {:.1} us",
        if spin { " spin" } else { "" },
        if low { " lowlatency" } else { "" },
        times[n / 2],
        times[n * 99 / 100]
    );
    let _ = child.kill();
    let _ = child.wait();
}
