//! Golden vectors: `tests/vectors/link_vectors.json` (and `docs/protocol.md`) must match
//! the encoder byte for byte, and the decoder must give back the message.
//!
//! `SEAM_WRITE_VECTORS=1 cargo test -p seam-link-protocol --test vectors` rewrites the
//! file from the messages below (review the diff: the bytes are the protocol).
#![allow(clippy::unwrap_used)]
#![allow(clippy::panic, clippy::indexing_slicing)]

use seam_hal::Instant;
use seam_link_protocol::session::{hello_key, session_key};
use seam_link_protocol::*;
use serde_json::{json, Value};

const PATH: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/vectors/link_vectors.json"
);

fn key() -> [u8; 32] {
    core::array::from_fn(|i| i as u8)
}

/// The session's nonces: the policy's `a0..af`, the controller's `b0..bf`.
const NP: Nonce = [
    0xa0, 0xa1, 0xa2, 0xa3, 0xa4, 0xa5, 0xa6, 0xa7, 0xa8, 0xa9, 0xaa, 0xab, 0xac, 0xad, 0xae, 0xaf,
];
const NC: Nonce = [
    0xb0, 0xb1, 0xb2, 0xb3, 0xb4, 0xb5, 0xb6, 0xb7, 0xb8, 0xb9, 0xba, 0xbb, 0xbc, 0xbd, 0xbe, 0xbf,
];

/// The key a vector is authenticated with, by name.
fn derived(name: &str) -> Key {
    let link = Key::new(key());
    match name {
        "hello_c2p" => hello_key(&link, Role::Controller),
        "hello_p2c" => hello_key(&link, Role::Policy),
        "session_c2p" => session_key(&link, Role::Controller, &NP, &NC),
        "session_p2c" => session_key(&link, Role::Policy, &NP, &NC),
        _ => panic!("no key {name}"),
    }
}

const KEYS: [&str; 4] = ["hello_c2p", "hello_p2c", "session_c2p", "session_p2c"];

/// A key's bytes, recovered from its behaviour: the derived keys are private, so the
/// vectors list them as HKDF outputs computed here from the same formula.
fn derived_hex(name: &str) -> String {
    use hmac::{Hmac, Mac};
    type H = Hmac<sha2::Sha256>;
    let (salt, info): (Vec<u8>, &str) = match name {
        "hello_c2p" => (vec![], "seam v3 hello c2p"),
        "hello_p2c" => (vec![], "seam v3 hello p2c"),
        "session_c2p" => ([NP, NC].concat(), "seam v3 data c2p"),
        "session_p2c" => ([NP, NC].concat(), "seam v3 data p2c"),
        _ => panic!("no key {name}"),
    };
    let mut m = <H as hmac::digest::KeyInit>::new_from_slice(&salt).unwrap();
    m.update(&key());
    let prk = m.finalize().into_bytes();
    let mut m = <H as hmac::digest::KeyInit>::new_from_slice(&prk).unwrap();
    m.update(info.as_bytes());
    m.update(&[1]);
    let okm: [u8; 32] = m.finalize().into_bytes().into();
    // The formula written out here and the crate's derivation agree.
    let mut probe = <H as hmac::digest::KeyInit>::new_from_slice(&okm).unwrap();
    probe.update(b"probe");
    assert_eq!(
        probe.finalize().into_bytes()[..16],
        derived(name).tag(b"probe"),
        "{name}"
    );
    hex(&okm)
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn v<const N: usize>(x: &[f32]) -> heapless::Vec<f32, N> {
    heapless::Vec::from_slice(x).unwrap()
}

struct Vector {
    name: &'static str,
    key: &'static str,
    sender: u8,
    counter: u64,
    dof: u8,
    h: u8,
    message: Message,
}

fn vectors() -> Vec<Vector> {
    let mut big = heapless::Vec::new();
    for j in 0..24 {
        for i in 0..20 {
            big.push((j as f32 - i as f32) / 16.0).unwrap();
        }
    }
    let hello = |s, nonce, echo| {
        Message::Hello(Hello {
            protocol_version: VERSION,
            dof: 2,
            h: 4,
            s,
            frame_period_us: 100_000,
            servo_period_us: 4_000,
            nonce,
            echo,
        })
    };
    let small = |name, key, sender, counter, message| Vector {
        name,
        key,
        sender,
        counter,
        dof: 2,
        h: 4,
        message,
    };
    vec![
        small("hello", "hello_p2c", 1, 0, hello(1, NP, NO_SESSION)),
        small("hello_answer", "hello_c2p", 0, 0, hello(1, NC, NP)),
        small("hello_refused", "hello_c2p", 0, 0, hello(2, NO_SESSION, NP)),
        small(
            "time_sync_request",
            "session_p2c",
            1,
            1,
            Message::TimeSyncRequest(TimeSyncRequest { t1_us: 1_000_000 }),
        ),
        small(
            "time_sync_reply",
            "session_c2p",
            0,
            1,
            Message::TimeSyncReply(TimeSyncReply {
                t1_us: 1_000_000,
                t2_us: 6_000_150,
                t3_us: 6_000_200,
            }),
        ),
        small(
            "inference_request",
            "session_c2p",
            0,
            2,
            Message::InferenceRequest(InferenceRequest {
                request_id: 42,
                t_obs_us: 2_000_000,
                d_est: 2,
                s: 1,
                h: 4,
                method: Method::Infer,
                state: v(&[0.5, -0.25]),
                plan: v(&[0.5, -0.25, 0.75, -0.5]),
                weights: v(&[1.0, 1.0, 0.5, 0.0]),
            }),
        ),
        small(
            "chunk",
            "session_p2c",
            1,
            2,
            Message::Chunk(Chunk {
                request_id: 42,
                t_obs_us: 2_000_000,
                dof: 2,
                h: 4,
                flags: 0,
                frames: v(&[0.5, -0.25, 0.625, -0.375, 0.75, -0.5, 0.875, -0.625]),
            }),
        ),
        small(
            "chunk_diverged",
            "session_p2c",
            1,
            3,
            Message::Chunk(Chunk {
                request_id: 44,
                t_obs_us: 2_400_000,
                dof: 2,
                h: 4,
                flags: Chunk::DIVERGED,
                frames: v(&[0.5, -0.25, 0.5, -0.125, 0.5, 0.0, 0.5, 0.125]),
            }),
        ),
        small(
            "status",
            "session_c2p",
            0,
            3,
            Message::Status(Status {
                state: RunState::Running,
                t_us: 30_000_000,
                counters: StatusCounters {
                    requests_sent: 300,
                    chunks_received: 299,
                    chunks_executed: 296,
                    chunks_stale: 2,
                    chunks_skipped: 130,
                    chunks_rejected: 1,
                    requests_lost: 1,
                    underruns: 1,
                    timeouts: 0,
                    faults: 0,
                    estops: 0,
                    servo_overruns: 3,
                    datagrams_accepted: 1_000,
                    messages: 700,
                    incomplete_dropped: 1,
                    rejects_sent: 5,
                    rejects_suppressed: 1,
                    rejects_received: 0,
                    dropped: [0, 0, 0, 0, 0, 0, 2, 1, 0, 0, 0, 0, 0, 0, 1, 2, 0, 1],
                },
            }),
        ),
        small(
            "telemetry",
            "session_c2p",
            0,
            4,
            Message::Telemetry(Telemetry {
                t_us: 3_000_000,
                d_est: 8,
                d_median: 7.5,
                d_p95: 11.25,
                tracking_error_max: 0.0009765625,
                servo_overruns: 2,
            }),
        ),
        small(
            "reject",
            "session_c2p",
            0,
            5,
            Message::Reject(Reject {
                reason: RejectReason::Stale,
                counter: 2,
                request_id: 42,
            }),
        ),
        Vector {
            name: "chunk_20x24_fragmented",
            key: "session_p2c",
            sender: 1,
            counter: 100,
            dof: 20,
            h: 24,
            message: Message::Chunk(Chunk {
                request_id: 43,
                t_obs_us: 2_400_000,
                dof: 20,
                h: 24,
                flags: 0,
                frames: big,
            }),
        },
    ]
}

fn fields(m: &Message) -> Value {
    match m {
        Message::Hello(x) => serde_json::to_value(x),
        Message::InferenceRequest(x) => serde_json::to_value(x),
        Message::Chunk(x) => serde_json::to_value(x),
        Message::TimeSyncRequest(x) => serde_json::to_value(x),
        Message::TimeSyncReply(x) => serde_json::to_value(x),
        Message::Status(x) => serde_json::to_value(x),
        Message::Telemetry(x) => serde_json::to_value(x),
        Message::Reject(x) => serde_json::to_value(x),
    }
    .unwrap()
}

fn render(vec: &Vector) -> Value {
    let mut body = vec![0u8; MAX_BODY];
    let n = vec.message.encode_body(&mut body).unwrap();
    let mut out = vec![0u8; 8192];
    let used = Sender::new(derived(vec.key), vec.sender, vec.counter)
        .encode(&vec.message, &mut out)
        .unwrap();
    json!({
        "name": vec.name,
        "kind": format!("{:?}", vec.message.kind()),
        "kind_byte": vec.message.kind() as u8,
        "key": vec.key,
        "sender": vec.sender,
        "counter": vec.counter,
        "config": { "dof": vec.dof, "h": vec.h },
        "message": fields(&vec.message),
        "body_hex": hex(&body[..n]),
        "datagrams_hex": datagrams(&out[..used]).map(hex).collect::<Vec<_>>(),
    })
}

fn document() -> Value {
    json!({
        "description": "seam link protocol v4 golden vectors: HMAC-SHA256/16 over header||payload under the named key derived by HKDF-SHA256; see docs/protocol.md",
        "version": VERSION,
        "key_hex": hex(&key()),
        "policy_nonce_hex": hex(&NP),
        "controller_nonce_hex": hex(&NC),
        "derived_keys_hex": KEYS.iter().map(|k| (k.to_string(), Value::from(derived_hex(k)))).collect::<serde_json::Map<_, _>>(),
        "max_datagram": MAX_DATAGRAM,
        "vectors": vectors().iter().map(render).collect::<Vec<_>>(),
    })
}

fn unhex(s: &str) -> Vec<u8> {
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
        .collect()
}

#[test]
fn golden_file_matches_encoder_and_decoder() {
    if std::env::var_os("SEAM_WRITE_VECTORS").is_some() {
        let text = serde_json::to_string_pretty(&document()).unwrap() + "\n";
        std::fs::write(PATH, text).unwrap();
    }
    let file: Value = serde_json::from_str(&std::fs::read_to_string(PATH).unwrap()).unwrap();
    assert_eq!(file["key_hex"], hex(&key()));
    let golden = file["vectors"].as_array().unwrap();
    let ours = vectors();
    assert_eq!(golden.len(), ours.len());
    for (g, vec) in golden.iter().zip(&ours) {
        // Encoder: same message fields, same bytes.
        assert_eq!(g, &render(vec), "vector {}", vec.name);
        // Decoder: the golden datagrams give back the message.
        // The receiver of the other end: the vector's hello key, and the session's key
        // of the vector's direction.
        let cfg = LinkConfig::new(vec.dof, vec.h).unwrap();
        let (hello, session) = if vec.key.ends_with("c2p") {
            ("hello_c2p", "session_c2p")
        } else {
            ("hello_p2c", "session_p2c")
        };
        let mut r = Receiver::new(derived(hello), cfg).with_session(derived(session));
        let dgs = g["datagrams_hex"].as_array().unwrap();
        let mut got = None;
        for d in dgs {
            got = r
                .receive(Instant::ZERO, &unhex(d.as_str().unwrap()))
                .unwrap();
        }
        assert_eq!(
            got.map(|x| x.message),
            Some(vec.message.clone()),
            "{}",
            vec.name
        );
    }
}

#[test]
fn no_vector_verifies_in_the_other_direction_or_another_session() {
    let link = Key::new(key());
    for vec in vectors() {
        let cfg = LinkConfig::new(vec.dof, vec.h).unwrap();
        let reflected = if vec.key.ends_with("c2p") {
            ("hello_p2c", "session_p2c")
        } else {
            ("hello_c2p", "session_c2p")
        };
        let mut back = Receiver::new(derived(reflected.0), cfg).with_session(derived(reflected.1));
        let other = [NP, NC].map(|mut n| {
            n[0] ^= 1;
            n
        });
        let role = if vec.key.ends_with("c2p") {
            Role::Controller
        } else {
            Role::Policy
        };
        let mut later = Receiver::new(derived(reflected.0), cfg)
            .with_session(session::session_key(&link, role, &other[0], &other[1]));
        let mut out = vec![0u8; 8192];
        let used = Sender::new(derived(vec.key), vec.sender, vec.counter)
            .encode(&vec.message, &mut out)
            .unwrap();
        for d in datagrams(&out[..used]) {
            assert_eq!(
                back.receive(Instant::ZERO, d),
                Err(DecodeError::BadMac),
                "{} reflected",
                vec.name
            );
            assert_eq!(
                later.receive(Instant::ZERO, d),
                Err(DecodeError::BadMac),
                "{} in another session",
                vec.name
            );
        }
    }
}

#[test]
fn documented_vectors_appear_in_protocol_md() {
    let doc = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/protocol.md"))
        .unwrap();
    let flat: String = doc.split_whitespace().collect();
    for vec in vectors().iter().filter(|v| v.dof == 2) {
        let g = render(vec);
        let d = g["datagrams_hex"][0].as_str().unwrap();
        assert!(
            flat.contains(d),
            "{} datagram not in docs/protocol.md",
            vec.name
        );
    }
}
