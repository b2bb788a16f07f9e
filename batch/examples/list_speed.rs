//! Times the listing of a prefix three ways, interleaved, `REPEATS` times each: the store's own
//! paged listing (`object_store` `list`, counting entries: the floor), `Location::list` (what
//! every batch command does: the listing, filtered to direct children with the photo
//! extensions, sorted) and that plus the shard selection of `freespace label --shard 0/N`.
//!
//!     cargo run --release -p freespace-batch --example list_speed -- URL [REPEATS]
//!
//! `URL`: a local folder, `file:///…` or `s3://bucket/prefix` (credentials and endpoint from
//! the `AWS_*` variables, as the commands take them).

use std::time::Instant;

use freespace_batch::{Location, ShardSpec, StoreConfig, Stores};
use futures::StreamExt;
use object_store::ObjectStore;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(url) = args.first() else {
        eprintln!("usage: list_speed URL [REPEATS]");
        std::process::exit(2);
    };
    let repeats: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(5);
    let stores = Stores::new(StoreConfig::default()).expect("stores");
    let loc = stores.location(url).expect("location");
    // The plain listing: object_store's own store for the same place.
    let (store, prefix): (Box<dyn ObjectStore>, object_store::path::Path) = match &loc {
        Location::Local(p) => (
            Box::new(object_store::local::LocalFileSystem::new_with_prefix(p).expect("local store")),
            object_store::path::Path::default(),
        ),
        Location::Remote(_) => {
            let u = url::Url::parse(url).expect("url");
            let (s, p) = object_store::parse_url_opts(&u, std::env::vars().filter(|(k, _)| k.starts_with("AWS_")).map(|(k, v)| (k.to_ascii_lowercase(), v))).expect("store");
            (s, p)
        }
    };
    let mut plain = Vec::new();
    let mut listed = Vec::new();
    let mut sharded = Vec::new();
    let mut n = (0, 0, 0);
    for _ in 0..repeats {
        let t = Instant::now();
        let c = stores.block_on(async {
            let mut s = store.list(Some(&prefix));
            let mut c = 0usize;
            while let Some(m) = s.next().await {
                m.expect("list");
                c += 1;
            }
            c
        });
        plain.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        let l = loc.list(&["png", "jpg", "jpeg"]).expect("Location::list");
        listed.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        let l2 = loc.list(&["png", "jpg", "jpeg"]).expect("Location::list");
        let shard = ShardSpec::new(0, l2.len().max(1) as u32).expect("shard");
        let mine = l2.iter().filter(|e| shard.owns(&e.name)).count();
        sharded.push(t.elapsed().as_secs_f64());
        n = (c, l.len(), mine);
    }
    let med = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    println!(
        "{url}: {} objects; median of {repeats}: object_store list {:.3} s, Location::list {:.3} s ({} photos), + shard 0/{} selection {:.3} s ({} picked)",
        n.0,
        med(&mut plain),
        med(&mut listed),
        n.1,
        n.1,
        med(&mut sharded),
        n.2
    );
}
