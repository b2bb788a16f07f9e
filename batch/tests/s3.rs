//! The object-store layer against a real S3-compatible server on loopback (moto's server,
//! authentication on; `tests/s3_server.py`): create-only puts (`If-None-Match: *`), listing,
//! streamed downloads, credentials from the standard variables, and a one-line error for a
//! missing bucket, refused credentials and an unreachable endpoint, each within its retries.
//! Skips with a message when python3 or moto[server] is missing.

mod common;

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use common::S3;
use freespace_batch::store::{StoreConfig, StoreError, Stores, Written};

fn stores(vars: Vec<(&'static str, String)>) -> Stores {
    let quick = StoreConfig { timeout: Duration::from_secs(20), connect_timeout: Duration::from_secs(2), retries: 2, retry_timeout: Duration::from_secs(5) };
    Stores::with_vars(quick, vars.into_iter().map(|(k, v)| (k.to_string(), v)).collect::<BTreeMap<_, _>>()).unwrap()
}

fn one_line(e: &StoreError) -> String {
    let m = e.to_string();
    assert!(!m.contains('\n'), "not one line: {m}");
    m
}

#[test]
fn create_only_puts_listing_and_downloads_on_a_real_s3_server() {
    let Some(s3) = S3::start("create_only_puts_listing_and_downloads_on_a_real_s3_server") else { return };
    let st = stores(s3.env());
    let loc = st.location(&s3.url("runs/a")).unwrap();
    loc.check_writable("0-of-1").unwrap();
    loc.check_readable().unwrap();
    // The probe object is gone again.
    assert!(loc.list(&[]).unwrap().is_empty());

    // Create-only: the second put of the same name leaves the first object as it was.
    assert_eq!(loc.put("m.png", b"first".to_vec(), false).unwrap(), Written::Created);
    assert_eq!(loc.put("m.png", b"second".to_vec(), false).unwrap(), Written::Existed);
    assert_eq!(loc.read("m.png").unwrap(), b"first");
    assert_eq!(loc.put("m.png", b"third".to_vec(), true).unwrap(), Written::Created);
    assert_eq!(loc.read("m.png").unwrap(), b"third");

    // Two writers racing for one name: exactly one creates it.
    let racers: Vec<_> = (0..4u8)
        .map(|i| {
            let l = loc.clone();
            std::thread::spawn(move || (i, l.put("race.png", vec![i; 1000], false).unwrap()))
        })
        .collect();
    let results: Vec<(u8, Written)> = racers.into_iter().map(|t| t.join().unwrap()).collect();
    let winners: Vec<u8> = results.iter().filter(|r| r.1 == Written::Created).map(|r| r.0).collect();
    assert_eq!(winners.len(), 1, "{results:?}");
    assert_eq!(loc.read("race.png").unwrap(), vec![winners[0]; 1000]);

    // Listing: direct children only, filtered by extension, sorted; sub-prefixes are not children.
    let big: Vec<u8> = (0..3_000_000u32).map(|i| (i % 251) as u8).collect();
    loc.put("log.bag", big.clone(), false).unwrap();
    loc.put("sub/deeper.png", b"x".to_vec(), false).unwrap();
    st.location(&s3.url("runs/ab")).unwrap().put("not-a-child.png", b"x".to_vec(), false).unwrap();
    let names: Vec<String> = loc.list(&["png"]).unwrap().into_iter().map(|e| e.name).collect();
    assert_eq!(names, ["m.png", "race.png"]);
    assert_eq!(loc.list(&[]).unwrap().iter().find(|e| e.name == "log.bag").map(|e| e.size), Some(3_000_000));

    // A streamed download is the object, byte for byte.
    let d = tempfile::tempdir().unwrap();
    loc.download("log.bag", &d.path().join("log.bag")).unwrap();
    assert_eq!(std::fs::read(d.path().join("log.bag")).unwrap(), big);
    assert!(matches!(loc.read("nothing.png"), Err(StoreError::NotFound(_))));
}

#[test]
fn a_missing_bucket_refused_credentials_and_an_unreachable_endpoint_are_one_line_errors() {
    let Some(s3) = S3::start("a_missing_bucket_refused_credentials_and_an_unreachable_endpoint_are_one_line_errors") else { return };

    let st = stores(s3.env());
    let e = st.location("s3://no-such-bucket/x").unwrap().check_writable("t").unwrap_err();
    let m = one_line(&e);
    assert!(matches!(e, StoreError::NoBucket { .. }) && m.contains("s3://no-such-bucket/x") && m.contains("create it"), "{m}");

    // A key the server does not know, and the right key with a wrong secret.
    for (key, secret) in [("AKIANOTAKEY".to_string(), s3.secret.clone()), (s3.key.clone(), "wrong".to_string())] {
        let mut env = s3.env();
        env[0].1 = key;
        env[1].1 = secret;
        let e = stores(env).location(&s3.url("x")).unwrap().check_readable().unwrap_err();
        let m = one_line(&e);
        assert!(matches!(e, StoreError::Credentials { .. }) && m.contains("AWS_ACCESS_KEY_ID"), "{m}");
    }

    // A port nobody listens on (bound, then closed): an error naming the endpoint, after the retries.
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let mut env = s3.env();
    env[2].1 = format!("http://127.0.0.1:{port}");
    let t = Instant::now();
    let e = stores(env).location(&s3.url("x")).unwrap().check_readable().unwrap_err();
    let m = one_line(&e);
    assert!(matches!(e, StoreError::Unreachable { .. }) && m.contains(&format!("127.0.0.1:{port}")) && m.contains("2 retries"), "{m}");
    eprintln!("unreachable endpoint: error after {:.1} s", t.elapsed().as_secs_f64());
}
