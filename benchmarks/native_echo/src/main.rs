//! The bare Zenoh echo of `benchmarks.service`, without Python: every sample on
//! `vehicle/*/mag/raw` is republished unchanged (payload and encoding) on the
//! vehicle's `heading` key, through one declared publisher per vehicle, the raw
//! key declared too (as `ZenohLink.subscribe` does). Loopback only, multicast
//! scouting and gossip off. Prints "echo ready" once subscribed; stops on SIGTERM
//! or SIGINT.
//!
//! Usage: native-echo PORT   (listens on tcp/127.0.0.1:PORT)
use std::collections::HashMap;

use tokio::signal::unix::{signal, SignalKind};

#[tokio::main(flavor = "multi_thread", worker_threads = 1)]
async fn main() {
    let port: u16 = match std::env::args().nth(1).map(|a| a.parse()) {
        Some(Ok(p)) => p,
        _ => {
            eprintln!("usage: native-echo PORT");
            std::process::exit(2);
        }
    };
    let mut config = zenoh::Config::default();
    for (key, value) in [
        ("mode", r#""peer""#.to_string()),
        ("listen/endpoints", format!(r#"["tcp/127.0.0.1:{port}"]"#)),
        ("connect/endpoints", "[]".to_string()),
        ("scouting/multicast/enabled", "false".to_string()),
        ("scouting/gossip/enabled", "false".to_string()),
    ] {
        config.insert_json5(key, &value).expect("zenoh config");
    }
    let session = zenoh::open(config).await.expect("cannot open the zenoh session");
    let sub = session.declare_subscriber("vehicle/*/mag/raw").await.expect("subscribe");
    let mut pubs: HashMap<String, zenoh::pubsub::Publisher<'static>> = HashMap::new();
    let mut declared = Vec::new();
    let mut term = signal(SignalKind::terminate()).expect("SIGTERM handler");
    let mut int = signal(SignalKind::interrupt()).expect("SIGINT handler");
    println!("echo ready");
    loop {
        tokio::select! {
            got = sub.recv_async() => {
                let Ok(sample) = got else { break };
                let key = sample.key_expr().as_str();
                if !pubs.contains_key(key) {
                    declared.push(session.declare_keyexpr(key.to_string()).await.expect("declare"));
                    let out = key.replace("/mag/raw", "/heading");
                    let publisher = session.declare_publisher(out).await.expect("publisher");
                    pubs.insert(key.to_string(), publisher);
                }
                let put = pubs[key].put(sample.payload().clone()).encoding(sample.encoding().clone());
                if let Err(e) = put.await {
                    eprintln!("put failed: {e}");
                }
            }
            _ = term.recv() => break,
            _ = int.recv() => break,
        }
    }
    drop(declared);
    let _ = session.close().await;
}
