//! Raw zenoh round trips (no env, no codec): a 64-byte request and a 27.7 kB reply, the size of
//! a 96x96x3 observation message, with the transport settings wmrun uses. Server in a child
//! process. `cargo run --release -p wm-env-zenoh --example rtt -- [get|querier|pubsub] [spin]
//! [lowlatency] [block] [wild] [callback] [copy]`.
//!
//! The last four add, one at a time, what wmrun's paired topics do beyond a bare pub/sub
//! round trip, so that their costs can be told apart: `block` sends with
//! `CongestionControl::Block`; `wild` has the server subscribe to `rtt/call/*` (as a simulator takes
//! every `call/<op>`); `callback` has the client's subscriber hand replies to a std channel from
//! a callback (as `net::Link`); `copy` copies the request and reply payloads into owned vectors
//! on both sides (as the codec's callers do). `work=N` spends N microseconds between a reply and
//! the next request, as an env step does; `yield` polls like `spin` but yields the core between
//! polls (as `net::Agent` waits for up to `spin_us`).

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
        secret_file: None,
    };
    let mut c = net.to_zenoh().unwrap();
    if lowlatency {
        c.insert_json5("transport/unicast/lowlatency", "true").unwrap();
        c.insert_json5("transport/unicast/qos/enabled", "false").unwrap();
    }
    zenoh::open(c).wait().unwrap()
}

fn main() {
    // The runtime wmrun uses (the server child inherits it), unless ZENOH_RUNTIME is set.
    // SAFETY: the first thing main does, before any thread starts.
    unsafe { wm_zenoh::session::use_runtime_default() };
    let args: Vec<String> = std::env::args().collect();
    let has = |s: &str| args.iter().any(|a| a == s);
    let low = has("lowlatency");
    let cc = if has("block") {
        zenoh::qos::CongestionControl::Block
    } else {
        zenoh::qos::CongestionControl::Drop
    };
    let copy = has("copy");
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
        let publisher = s
            .declare_publisher("rtt/rep")
            .congestion_control(cc)
            .express(true)
            .wait()
            .unwrap();
        let _sub = s
            .declare_subscriber(if has("wild") { "rtt/call/*" } else { "rtt/call/req" })
            .callback(move |sample| {
                if copy {
                    let req = sample.payload().to_bytes().into_owned();
                    let mut rep = Vec::with_capacity(REPLY);
                    rep.extend_from_slice(&out);
                    rep[0] = req[0];
                    let _ = publisher.put(rep).wait();
                } else {
                    let _ = publisher.put(out.clone()).wait();
                }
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
        .args(["lowlatency", "block", "wild", "copy"].into_iter().filter(|a| has(a)))
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufRead::read_line(&mut std::io::BufReader::new(child.stdout.take().unwrap()), &mut line).unwrap();
    let s = session(false, low);
    std::thread::sleep(Duration::from_millis(500));
    let spin = has("spin") || has("yield");
    let pause = || {
        if has("yield") {
            std::thread::yield_now();
        } else {
            std::hint::spin_loop();
        }
    };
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
    // One subscriber of the replies: a FIFO one, or (`callback`) one feeding a std channel.
    let callback = has("callback");
    let (tx, rx) = std::sync::mpsc::channel::<Vec<u8>>();
    let sub = (!callback).then(|| s.declare_subscriber("rtt/rep").wait().unwrap());
    let _cb = callback.then(|| {
        s.declare_subscriber("rtt/rep")
            .callback(move |sample| {
                let _ = tx.send(sample.payload().to_bytes().into_owned());
            })
            .wait()
            .unwrap()
    });
    let publisher = s
        .declare_publisher("rtt/call/req")
        .congestion_control(cc)
        .express(true)
        .wait()
        .unwrap();
    // `work=N`: N microseconds of busy work between a reply and the next request (outside the
    // measured time), as an env step's decoding and copying are.
    let work = args
        .iter()
        .find_map(|a| a.strip_prefix("work="))
        .map_or(0, |w| w.parse::<u64>().expect("work=<microseconds>"));
    for i in 0..n + 200 {
        let w = Instant::now();
        while w.elapsed() < Duration::from_micros(work) {
            std::hint::spin_loop();
        }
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
                        pause();
                    }
                } else {
                    rx.recv().unwrap().result().unwrap().payload().len()
                }
            }
            _ if callback => {
                publisher.put(vec![1u8; 64]).wait().unwrap();
                rx.recv_timeout(Duration::from_secs(5)).unwrap().len()
            }
            _ => {
                let sub = sub.as_ref().expect("a FIFO subscriber");
                publisher.put(vec![1u8; 64]).wait().unwrap();
                if spin {
                    loop {
                        if let Some(r) = sub.try_recv().unwrap() {
                            break r.payload().len();
                        }
                        pause();
                    }
                } else {
                    let r = sub.recv().unwrap();
                    if copy {
                        r.payload().to_bytes().into_owned().len()
                    } else {
                        r.payload().len()
                    }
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
        "{mode}{}: mean {mean:.1} us, p50 {:.1} us, p99 {:.1} us",
        ["spin", "yield", "lowlatency", "block", "wild", "callback", "copy"]
            .into_iter()
            .filter(|a| has(a))
            .map(|a| format!(" {a}"))
            .collect::<String>(),
        times[n / 2],
        times[n * 99 / 100]
    );
    let _ = child.kill();
    let _ = child.wait();
}
