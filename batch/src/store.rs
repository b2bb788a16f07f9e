//! Where inputs are read and outputs written: a local folder (a plain path or `file://`) or an
//! object-store prefix through the Apache Arrow `object_store` crate: `s3://bucket/prefix`
//! (also `s3a://`), `gs://bucket/prefix`, `az://container/prefix` (also `azure://`, `adl://`,
//! `abfs://`, `abfss://`) and `http(s)://host/path` (read-only). Credentials, region and
//! endpoint come from each provider's standard environment variables (`AWS_ACCESS_KEY_ID`,
//! `AWS_SECRET_ACCESS_KEY`, `AWS_REGION`, `AWS_ENDPOINT`, `AWS_ALLOW_HTTP`,
//! `GOOGLE_APPLICATION_CREDENTIALS`, `AZURE_STORAGE_ACCOUNT_NAME`, `AZURE_STORAGE_ACCOUNT_KEY`, …).
//!
//! Outputs are created atomically and never clobbered unless asked: locally a temporary file in
//! the target folder, then a hard link to the final name (fails if it exists), on object stores
//! `PutMode::Create` (S3 `If-None-Match: *`, GCS `ifGenerationMatch=0`, Azure `If-None-Match`).
//! Every request has a timeout and a bounded number of retries ([`StoreConfig`]), so an
//! unreachable endpoint is an error within seconds, not a hang.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use futures::StreamExt;
use object_store::aws::{AmazonS3Builder, AmazonS3ConfigKey};
use object_store::azure::{AzureConfigKey, MicrosoftAzureBuilder};
use object_store::gcp::{GoogleCloudStorageBuilder, GoogleConfigKey};
use object_store::http::HttpBuilder;
use object_store::path::Path as ObjPath;
use object_store::{BackoffConfig, ClientConfigKey, ObjectStore, ObjectStoreExt, PutMode, PutOptions, PutPayload, RetryConfig};
use thiserror::Error;
use tokio::io::AsyncWriteExt;

/// Request timeouts and retries of every object-store request, from the environment (defaults
/// in brackets): `FREESPACE_STORE_TIMEOUT` (60 s, a whole request), `FREESPACE_STORE_CONNECT_TIMEOUT`
/// (5 s), `FREESPACE_STORE_RETRIES` (3, with exponential backoff from 100 ms) and
/// `FREESPACE_STORE_RETRY_TIMEOUT` (30 s, no retry starts after it). A provider's own variables
/// (`AWS_TIMEOUT`, `GOOGLE_CONNECT_TIMEOUT`, …) override the timeouts for that provider.
#[derive(Debug, Clone, PartialEq)]
pub struct StoreConfig {
    /// Whole-request timeout (bodies of masks and photos are small; logs stream in parts).
    pub timeout: Duration,
    /// TCP/TLS connect timeout.
    pub connect_timeout: Duration,
    /// Retries of a failed request (connect errors, 5xx, throttling).
    pub retries: usize,
    /// No retry is started after this long since the first try.
    pub retry_timeout: Duration,
}

impl Default for StoreConfig {
    fn default() -> Self {
        StoreConfig {
            timeout: Duration::from_secs(60),
            connect_timeout: Duration::from_secs(5),
            retries: 3,
            retry_timeout: Duration::from_secs(30),
        }
    }
}

impl StoreConfig {
    /// The defaults overridden by the `FREESPACE_STORE_*` variables (seconds, or a count);
    /// an unparsable value is an error naming it.
    pub fn from_env() -> Result<Self, StoreError> {
        let mut c = StoreConfig::default();
        let secs = |var: &str| -> Result<Option<Duration>, StoreError> {
            match std::env::var(var) {
                Ok(v) => v
                    .trim()
                    .parse::<f64>()
                    .ok()
                    .filter(|s| s.is_finite() && *s > 0.0)
                    .map(|s| Some(Duration::from_secs_f64(s)))
                    .ok_or_else(|| StoreError::Config(format!("{var}={v:?} is not a positive number of seconds"))),
                Err(_) => Ok(None),
            }
        };
        if let Some(d) = secs("FREESPACE_STORE_TIMEOUT")? {
            c.timeout = d;
        }
        if let Some(d) = secs("FREESPACE_STORE_CONNECT_TIMEOUT")? {
            c.connect_timeout = d;
        }
        if let Some(d) = secs("FREESPACE_STORE_RETRY_TIMEOUT")? {
            c.retry_timeout = d;
        }
        if let Ok(v) = std::env::var("FREESPACE_STORE_RETRIES") {
            c.retries = v
                .trim()
                .parse()
                .map_err(|_| StoreError::Config(format!("FREESPACE_STORE_RETRIES={v:?} is not a count")))?;
        }
        Ok(c)
    }

    fn retry(&self) -> RetryConfig {
        RetryConfig {
            backoff: BackoffConfig { init_backoff: Duration::from_millis(100), max_backoff: Duration::from_secs(5), base: 2.0 },
            max_retries: self.retries,
            retry_timeout: self.retry_timeout,
        }
    }

    fn client_pairs(&self) -> [(ClientConfigKey, String); 2] {
        [
            (ClientConfigKey::Timeout, format!("{}ms", self.timeout.as_millis())),
            (ClientConfigKey::ConnectTimeout, format!("{}ms", self.connect_timeout.as_millis())),
        ]
    }
}

/// A storage problem, in one line naming the URL and what to do.
#[derive(Debug, Error)]
pub enum StoreError {
    /// A URL whose scheme no store handles.
    #[error("{url}: unknown scheme {scheme:?}; use s3://, gs://, az:// (or abfs[s]://), http(s):// (read-only), file:// or a plain path")]
    UnknownScheme {
        /// As given.
        url: String,
        /// Its scheme.
        scheme: String,
    },
    /// A URL that does not parse or lacks its bucket.
    #[error("{url}: {detail}")]
    BadUrl {
        /// As given.
        url: String,
        /// What is wrong and the fix.
        detail: String,
    },
    /// A bad `FREESPACE_STORE_*` value or store configuration.
    #[error("{0}")]
    Config(String),
    /// Writing to a read-only location.
    #[error("{0}: http(s) URLs are read-only; write the outputs to s3://, gs://, az:// or a local folder")]
    ReadOnly(String),
    /// The bucket or container does not exist.
    #[error("{url}: the bucket does not exist ({detail}); create it or fix the bucket name in the URL")]
    NoBucket {
        /// The location.
        url: String,
        /// The store's message.
        detail: String,
    },
    /// Credentials missing or refused.
    #[error("{url}: the store refused the credentials ({detail}); check {vars}")]
    Credentials {
        /// The location.
        url: String,
        /// The store's message.
        detail: String,
        /// The variables that hold them.
        vars: &'static str,
    },
    /// The endpoint could not be reached within the timeouts and retries.
    #[error("{url}: cannot reach the store after {retries} retries within {timeout_s:.0} s ({detail}); check the endpoint ({endpoint}) and the network")]
    Unreachable {
        /// The location.
        url: String,
        /// Retries made.
        retries: usize,
        /// The retry deadline.
        timeout_s: f64,
        /// The endpoint in use.
        endpoint: String,
        /// The cause.
        detail: String,
    },
    /// An object or file that does not exist.
    #[error("{0} does not exist")]
    NotFound(String),
    /// Any other failure of a request or a local file operation.
    #[error("{url}: {detail}")]
    Other {
        /// The object or file.
        url: String,
        /// What failed.
        detail: String,
    },
}

impl StoreError {
    /// A problem that a retry of the whole shard may fix (network, throttling), as opposed to a
    /// configuration or input problem that every retry would hit again.
    pub fn is_transient(&self) -> bool {
        matches!(self, StoreError::Unreachable { .. } | StoreError::Other { .. })
    }
}

/// One line: whitespace runs collapsed, at most 300 characters (stores put XML bodies in errors).
fn one_line(s: impl std::fmt::Display) -> String {
    let s = s.to_string().split_whitespace().collect::<Vec<_>>().join(" ");
    if s.chars().count() > 300 {
        format!("{}…", s.chars().take(300).collect::<String>())
    } else {
        s
    }
}

/// What an outcome of a create-only write was.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Written {
    /// The object was created (or overwritten, when asked).
    Created,
    /// It existed already and was left as it was (another try of the same shard wrote it).
    Existed,
}

/// A listed object: its name relative to the location and its size.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct Entry {
    /// The name below the location (no `/` for direct children).
    pub name: String,
    /// Bytes.
    pub size: u64,
}

/// The shared async runtime, timeouts and provider variables of every location.
#[derive(Debug, Clone)]
pub struct Stores {
    rt: Arc<tokio::runtime::Runtime>,
    config: StoreConfig,
    /// The `AWS_*`, `GOOGLE_*` and `AZURE_*` variables the stores are configured from.
    vars: Arc<BTreeMap<String, String>>,
}

impl Stores {
    /// A runtime of two I/O threads (transfers overlap labelling; the CPU belongs to the
    /// models); the providers' variables are read from the process environment.
    pub fn new(config: StoreConfig) -> Result<Self, StoreError> {
        let vars = std::env::vars().filter(|(k, _)| PROVIDER_PREFIXES.iter().any(|p| k.starts_with(p))).collect();
        Stores::with_vars(config, vars)
    }

    /// [`Stores::new`] with the providers' variables given instead of read from the
    /// environment (`AWS_ACCESS_KEY_ID` → value, …; other names are ignored).
    pub fn with_vars(config: StoreConfig, vars: BTreeMap<String, String>) -> Result<Self, StoreError> {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("freespace-store")
            .enable_all()
            .build()
            .map_err(|e| StoreError::Config(format!("cannot start the I/O runtime: {e}")))?;
        Ok(Stores { rt: Arc::new(rt), config, vars: Arc::new(vars) })
    }

    fn var(&self, k: &str) -> Option<String> {
        self.vars.get(k).cloned()
    }

    /// The variables starting with `prefix`, their names lower-cased (the builders' config keys).
    fn pairs(&self, prefix: &str) -> Vec<(String, String)> {
        self.vars.iter().filter(|(k, _)| k.starts_with(prefix)).map(|(k, v)| (k.to_ascii_lowercase(), v.clone())).collect()
    }

    /// [`Stores::new`] with [`StoreConfig::from_env`].
    pub fn from_env() -> Result<Self, StoreError> {
        Stores::new(StoreConfig::from_env()?)
    }

    /// The timeouts in use.
    pub fn config(&self) -> &StoreConfig {
        &self.config
    }

    /// Runs a future on the I/O runtime from synchronous code.
    pub fn block_on<F: std::future::Future>(&self, f: F) -> F::Output {
        self.rt.block_on(f)
    }

    /// Spawns a future on the I/O runtime (a prefetch that overlaps work).
    pub fn spawn<F>(&self, f: F) -> tokio::task::JoinHandle<F::Output>
    where
        F: std::future::Future + Send + 'static,
        F::Output: Send + 'static,
    {
        self.rt.spawn(f)
    }

    /// Parses a location: a URL with a scheme, else a local path. Nothing is contacted yet.
    pub fn location(&self, s: &str) -> Result<Location, StoreError> {
        Location::parse(s, self)
    }
}

/// A folder or object-store prefix; file names are joined below it with `/`.
#[derive(Debug, Clone)]
pub enum Location {
    /// A local folder (or file).
    Local(PathBuf),
    /// An object-store prefix.
    Remote(Remote),
}

/// An object-store prefix.
#[derive(Clone)]
pub struct Remote {
    /// The URL as given, without a trailing `/`.
    pub url: String,
    store: Arc<dyn ObjectStore>,
    prefix: ObjPath,
    writable: bool,
    /// Credentials hint for errors.
    vars: &'static str,
    endpoint: String,
    stores: Stores,
}

impl std::fmt::Debug for Remote {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Remote({})", self.url)
    }
}

/// The variables the stores are configured from.
const PROVIDER_PREFIXES: [&str; 3] = ["AWS_", "GOOGLE_", "AZURE_"];

impl Location {
    /// See [`Stores::location`].
    pub fn parse(s: &str, stores: &Stores) -> Result<Location, StoreError> {
        let Some((scheme, _)) = s.split_once("://") else {
            return Ok(Location::Local(PathBuf::from(s)));
        };
        let scheme = scheme.to_ascii_lowercase();
        let bad = |detail: String| StoreError::BadUrl { url: s.to_string(), detail };
        let url = url::Url::parse(s).map_err(|e| bad(format!("not a URL ({e})")))?;
        if scheme == "file" {
            let p = url.to_file_path().map_err(|_| bad("a file:// URL needs an absolute path (file:///data/photos)".into()))?;
            return Ok(Location::Local(p));
        }
        let trimmed = s.trim_end_matches('/').to_string();
        let c = &stores.config;
        let host = url.host_str().unwrap_or("").to_string();
        let needs_bucket = |what: &str| bad(format!("no {what} in the URL; write {scheme}://{what}/prefix"));
        let (store, writable, vars, endpoint): (Arc<dyn ObjectStore>, bool, &'static str, String) = match scheme.as_str() {
            "s3" | "s3a" => {
                if host.is_empty() {
                    return Err(needs_bucket("bucket"));
                }
                let mut b = AmazonS3Builder::new();
                for (k, v) in c.client_pairs() {
                    b = b.with_config(AmazonS3ConfigKey::Client(k), v);
                }
                for (k, v) in stores.pairs("AWS_") {
                    if let Ok(key) = k.parse() {
                        b = b.with_config(key, v);
                    }
                }
                let endpoint = stores.var("AWS_ENDPOINT").or_else(|| stores.var("AWS_ENDPOINT_URL")).unwrap_or_else(|| "AWS S3".into());
                let b = b.with_bucket_name(host.clone()).with_retry(c.retry());
                let store = b.build().map_err(|e| StoreError::Config(format!("{s}: {}", one_line(e))))?;
                (Arc::new(store), true, "AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY (and AWS_ENDPOINT, AWS_REGION)", endpoint)
            }
            "gs" => {
                if host.is_empty() {
                    return Err(needs_bucket("bucket"));
                }
                let mut b = GoogleCloudStorageBuilder::new();
                for (k, v) in c.client_pairs() {
                    b = b.with_config(GoogleConfigKey::Client(k), v);
                }
                for (k, v) in stores.pairs("GOOGLE_") {
                    if let Ok(key) = k.parse() {
                        b = b.with_config(key, v);
                    }
                }
                let store = b.with_bucket_name(host.clone()).with_retry(c.retry()).build().map_err(|e| StoreError::Config(format!("{s}: {}", one_line(e))))?;
                (Arc::new(store), true, "GOOGLE_APPLICATION_CREDENTIALS (or GOOGLE_SERVICE_ACCOUNT_KEY)", "Google Cloud Storage".into())
            }
            "az" | "azure" | "adl" | "abfs" | "abfss" => {
                if host.is_empty() {
                    return Err(needs_bucket("container"));
                }
                let mut b = MicrosoftAzureBuilder::new();
                for (k, v) in c.client_pairs() {
                    b = b.with_config(AzureConfigKey::Client(k), v);
                }
                for (k, v) in stores.pairs("AZURE_") {
                    if let Ok(key) = k.parse() {
                        b = b.with_config(key, v);
                    }
                }
                let store = b.with_url(s).with_retry(c.retry()).build().map_err(|e| StoreError::Config(format!("{s}: {}", one_line(e))))?;
                (Arc::new(store), true, "AZURE_STORAGE_ACCOUNT_NAME and AZURE_STORAGE_ACCOUNT_KEY (or AZURE_STORAGE_SAS_KEY)", "Azure Blob Storage".into())
            }
            "http" | "https" => {
                let base = &url[..url::Position::BeforePath];
                let mut b = HttpBuilder::new().with_url(base).with_retry(c.retry());
                for (k, v) in c.client_pairs() {
                    b = b.with_config(k, v);
                }
                if scheme == "http" {
                    b = b.with_config(ClientConfigKey::AllowHttp, "true");
                }
                let store = b.build().map_err(|e| StoreError::Config(format!("{s}: {}", one_line(e))))?;
                (Arc::new(store), false, "the URL's access", base.to_string())
            }
            other => return Err(StoreError::UnknownScheme { url: s.to_string(), scheme: other.to_string() }),
        };
        // The prefix: for every scheme, the URL's path (S3/GCS: below the bucket; Azure az://container/…).
        let path = match scheme.as_str() {
            "abfs" | "abfss" if url.username().is_empty() => {
                // abfss://container@account.dfs.core.windows.net/path and abfss://account.dfs…/container/path
                url.path().trim_start_matches('/').split_once('/').map_or("", |(_, p)| p).to_string()
            }
            _ => url.path().trim_start_matches('/').to_string(),
        };
        let prefix = ObjPath::from_url_path(&path).map_err(|e| bad(format!("bad path ({})", one_line(e))))?;
        Ok(Location::Remote(Remote { url: trimmed, store, prefix, writable, vars, endpoint, stores: stores.clone() }))
    }

    /// The location `name` below this one (a sub-folder or a longer prefix).
    pub fn child(&self, name: &str) -> Location {
        match self {
            Location::Local(p) => Location::Local(p.join(name)),
            Location::Remote(r) => {
                let mut c = r.clone();
                c.prefix = r.key(name);
                c.url = format!("{}/{}", r.url, name.trim_matches('/'));
                Location::Remote(c)
            }
        }
    }

    /// The location as the user wrote it (a URL or a path).
    pub fn display(&self) -> String {
        match self {
            Location::Local(p) => p.display().to_string(),
            Location::Remote(r) => r.url.clone(),
        }
    }

    /// Whether it is an object-store prefix.
    pub fn is_remote(&self) -> bool {
        matches!(self, Location::Remote(_))
    }

    /// The local path, if local.
    pub fn local(&self) -> Option<&Path> {
        match self {
            Location::Local(p) => Some(p),
            Location::Remote(_) => None,
        }
    }

    /// `self/name` as a URL or path (for logs and messages).
    pub fn join_display(&self, name: &str) -> String {
        match self {
            Location::Local(p) => p.join(name).display().to_string(),
            Location::Remote(r) => format!("{}/{name}", r.url),
        }
    }

    /// Files directly below the location (no sub-folders), streamed from the store's listing,
    /// whose name ends with one of `exts` (lower-case, without the dot; empty = all), sorted by
    /// name. A local file (not a folder) lists as itself.
    pub fn list(&self, exts: &[&str]) -> Result<Vec<Entry>, StoreError> {
        let keep = |name: &str| {
            exts.is_empty()
                || name.rsplit_once('.').is_some_and(|(_, e)| exts.iter().any(|x| x.eq_ignore_ascii_case(e)))
        };
        let mut out = Vec::new();
        match self {
            Location::Local(p) => {
                let err = |e: std::io::Error| StoreError::Other { url: p.display().to_string(), detail: e.to_string() };
                if p.is_file() {
                    let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                    out.push(Entry { name, size: std::fs::metadata(p).map_err(err)?.len() });
                    return Ok(out);
                }
                if !p.exists() {
                    return Err(StoreError::NotFound(p.display().to_string()));
                }
                for e in std::fs::read_dir(p).map_err(err)? {
                    let e = e.map_err(err)?;
                    let name = e.file_name().to_string_lossy().into_owned();
                    // Follows symbolic links (a folder of links to photos lists its photos).
                    let md = std::fs::metadata(e.path()).map_err(err)?;
                    if md.is_file() && keep(&name) && !name.starts_with('.') {
                        out.push(Entry { name, size: md.len() });
                    }
                }
            }
            Location::Remote(r) => {
                let prefix = (!r.prefix.as_ref().is_empty()).then_some(&r.prefix);
                let depth = r.prefix.parts().count();
                let store = r.store.clone();
                out = r.stores.block_on(async {
                    let mut s = store.list(prefix);
                    let mut v = Vec::new();
                    while let Some(m) = s.next().await {
                        let m = m.map_err(|e| r.error("", e))?;
                        let parts: Vec<_> = m.location.parts().skip(depth).collect();
                        if parts.len() == 1 {
                            let name = parts[0].as_ref().to_string();
                            if keep(&name) && !name.starts_with('.') {
                                v.push(Entry { name, size: m.size });
                            }
                        }
                    }
                    Ok::<_, StoreError>(v)
                })?;
            }
        }
        out.sort();
        Ok(out)
    }

    /// The names directly below the location (an output folder's existing files), as a set.
    pub fn names(&self) -> Result<BTreeSet<String>, StoreError> {
        match self {
            Location::Local(p) if !p.exists() => Ok(BTreeSet::new()),
            _ => Ok(self.list(&[])?.into_iter().map(|e| e.name).collect()),
        }
    }

    /// Checks before any work that outputs can be written here: creates the local folder, or
    /// writes and deletes a probe object `.freespace-probe-<tag>` (bucket, credentials, endpoint).
    pub fn check_writable(&self, tag: &str) -> Result<(), StoreError> {
        match self {
            Location::Local(p) => {
                let err = |e: std::io::Error| StoreError::Other {
                    url: p.display().to_string(),
                    detail: format!("not writable ({e}); pass an output folder you can write to"),
                };
                std::fs::create_dir_all(p).map_err(err)?;
                let probe = p.join(format!(".freespace-probe-{tag}-{}", std::process::id()));
                std::fs::write(&probe, b"probe").map_err(err)?;
                std::fs::remove_file(&probe).map_err(err)
            }
            Location::Remote(r) => {
                if !r.writable {
                    return Err(StoreError::ReadOnly(r.url.clone()));
                }
                let key = r.key(&format!(".freespace-probe-{tag}"));
                r.stores.block_on(async {
                    r.store.put(&key, PutPayload::from_static(b"probe")).await.map_err(|e| r.error("", e))?;
                    r.store.delete(&key).await.map_err(|e| r.error("", e))
                })
            }
        }
    }

    /// Checks before any work that the location can be listed (bucket, credentials, endpoint).
    pub fn check_readable(&self) -> Result<(), StoreError> {
        match self {
            Location::Local(p) if !p.exists() => Err(StoreError::NotFound(p.display().to_string())),
            Location::Local(_) => Ok(()),
            Location::Remote(r) => {
                let prefix = (!r.prefix.as_ref().is_empty()).then_some(&r.prefix);
                r.stores.block_on(async {
                    let mut s = r.store.list(prefix);
                    match s.next().await {
                        Some(Err(e)) => Err(r.error("", e)),
                        _ => Ok(()),
                    }
                })
            }
        }
    }

    /// Copies `name` to the local file `dest`, streamed in the store's chunks (memory: one
    /// chunk; disk: the object). Locally a plain copy.
    pub fn download(&self, name: &str, dest: &Path) -> Result<(), StoreError> {
        match self {
            Location::Local(p) => {
                let src = if p.is_file() { p.clone() } else { p.join(name) };
                std::fs::copy(&src, dest).map(|_| ()).map_err(|e| StoreError::Other { url: src.display().to_string(), detail: e.to_string() })
            }
            Location::Remote(r) => r.stores.block_on(r.clone().download_async(name.to_string(), dest.to_path_buf())),
        }
    }

    /// A local path to read `name` from: the file itself when local, else a download into
    /// `scratch` (the caller deletes it).
    pub fn fetch_to(&self, name: &str, scratch: &Path) -> Result<PathBuf, StoreError> {
        match self {
            Location::Local(p) if p.is_file() => Ok(p.clone()),
            Location::Local(p) => Ok(p.join(name)),
            Location::Remote(_) => {
                let dest = scratch.join(name);
                self.download(name, &dest)?;
                Ok(dest)
            }
        }
    }

    /// Reads a whole (small) object: a run log, a list file.
    pub fn read(&self, name: &str) -> Result<Vec<u8>, StoreError> {
        match self {
            Location::Local(p) => {
                let f = if name.is_empty() { p.clone() } else { p.join(name) };
                std::fs::read(&f).map_err(|e| match e.kind() {
                    std::io::ErrorKind::NotFound => StoreError::NotFound(f.display().to_string()),
                    _ => StoreError::Other { url: f.display().to_string(), detail: e.to_string() },
                })
            }
            Location::Remote(r) => {
                let key = if name.is_empty() { r.prefix.clone() } else { r.key(name) };
                r.stores.block_on(async {
                    let g = r.store.get(&key).await.map_err(|e| r.error(name, e))?;
                    g.bytes().await.map(|b| b.to_vec()).map_err(|e| r.error(name, e))
                })
            }
        }
    }

    /// Writes `bytes` as `name`: create-only ([`Written::Existed`] when it is there already)
    /// unless `overwrite`. Atomic: readers see the whole object or none.
    pub fn put(&self, name: &str, bytes: Vec<u8>, overwrite: bool) -> Result<Written, StoreError> {
        match self {
            Location::Local(p) => put_local(&p.join(name), &bytes, overwrite),
            Location::Remote(r) => r.stores.block_on(r.clone().put_async(name.to_string(), bytes, overwrite)),
        }
    }

    /// [`Location::put`] of a local file's bytes.
    pub fn put_file(&self, name: &str, file: &Path, overwrite: bool) -> Result<Written, StoreError> {
        match self {
            Location::Local(p) => {
                let dest = p.join(name);
                if overwrite {
                    std::fs::rename(file, &dest).or_else(|_| std::fs::copy(file, &dest).map(|_| ()))
                        .map(|_| Written::Created)
                        .map_err(|e| StoreError::Other { url: dest.display().to_string(), detail: e.to_string() })
                } else {
                    // Same folder tree: a hard link is an atomic create-only publish.
                    match std::fs::hard_link(file, &dest) {
                        Ok(()) => Ok(Written::Created),
                        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => Ok(Written::Existed),
                        Err(_) => {
                            let bytes = std::fs::read(file).map_err(|e| StoreError::Other { url: file.display().to_string(), detail: e.to_string() })?;
                            put_local(&dest, &bytes, false)
                        }
                    }
                }
            }
            Location::Remote(_) => {
                let bytes = std::fs::read(file).map_err(|e| StoreError::Other { url: file.display().to_string(), detail: e.to_string() })?;
                self.put(name, bytes, overwrite)
            }
        }
    }
}

/// Temp file in the same folder, then a hard link (create-only) or a rename (overwrite).
fn put_local(dest: &Path, bytes: &[u8], overwrite: bool) -> Result<Written, StoreError> {
    let err = |e: std::io::Error| StoreError::Other { url: dest.display().to_string(), detail: e.to_string() };
    let dir = dest.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(err)?;
    let name = dest.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    // The owner in the name lets a later run remove it if this process is killed (scratch::sweep).
    let tmp = dir.join(format!(".{name}.{}.part", crate::scratch::owner()));
    std::fs::write(&tmp, bytes).map_err(err)?;
    let r = if overwrite {
        std::fs::rename(&tmp, dest).map(|_| Written::Created)
    } else {
        match std::fs::hard_link(&tmp, dest) {
            Ok(()) => Ok(Written::Created),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => Ok(Written::Existed),
            Err(e) => Err(e),
        }
    };
    let _ = std::fs::remove_file(&tmp);
    r.map_err(err)
}

impl Remote {
    fn key(&self, name: &str) -> ObjPath {
        name.split('/').filter(|p| !p.is_empty()).fold(self.prefix.clone(), |k, part| k.join(part))
    }

    /// One-line error for a failed request on `name` (empty: the prefix itself).
    fn error(&self, name: &str, e: object_store::Error) -> StoreError {
        let url = if name.is_empty() { self.url.clone() } else { format!("{}/{name}", self.url) };
        let msg = one_line(&e);
        let has = |s: &str| msg.contains(s);
        match e {
            object_store::Error::NotFound { .. } if has("NoSuchBucket") || has("ContainerNotFound") || has("bucket does not exist") => {
                StoreError::NoBucket { url: self.url.clone(), detail: short(&msg) }
            }
            object_store::Error::NotFound { .. } => StoreError::NotFound(url),
            object_store::Error::PermissionDenied { .. } | object_store::Error::Unauthenticated { .. } => {
                StoreError::Credentials { url: self.url.clone(), detail: short(&msg), vars: self.vars }
            }
            _ if has("NoSuchBucket") => StoreError::NoBucket { url: self.url.clone(), detail: short(&msg) },
            _ if has("InvalidAccessKeyId") || has("SignatureDoesNotMatch") || has("AccessDenied") || has("403 Forbidden") || has("Missing credentials") => {
                StoreError::Credentials { url: self.url.clone(), detail: short(&msg), vars: self.vars }
            }
            _ if has("error sending request") || has("Connection refused") || has("connect") || has("timed out") || has("dns error") => {
                let c = self.stores.config();
                StoreError::Unreachable {
                    url: self.url.clone(),
                    retries: c.retries,
                    timeout_s: c.retry_timeout.as_secs_f64(),
                    endpoint: self.endpoint.clone(),
                    detail: short(&msg),
                }
            }
            _ => StoreError::Other { url, detail: msg },
        }
    }

    async fn download_async(self, name: String, dest: PathBuf) -> Result<(), StoreError> {
        let key = self.key(&name);
        let ferr = |e: std::io::Error| StoreError::Other { url: dest.display().to_string(), detail: e.to_string() };
        let g = self.store.get(&key).await.map_err(|e| self.error(&name, e))?;
        let part = dest.with_extension("part");
        let mut f = tokio::fs::File::create(&part).await.map_err(ferr)?;
        let mut s = g.into_stream();
        while let Some(chunk) = s.next().await {
            let chunk = chunk.map_err(|e| self.error(&name, e))?;
            f.write_all(&chunk).await.map_err(ferr)?;
        }
        f.flush().await.map_err(ferr)?;
        drop(f);
        tokio::fs::rename(&part, &dest).await.map_err(ferr)
    }

    async fn put_async(self, name: String, bytes: Vec<u8>, overwrite: bool) -> Result<Written, StoreError> {
        let key = self.key(&name);
        let mode = if overwrite { PutMode::Overwrite } else { PutMode::Create };
        let opts = PutOptions { mode, ..Default::default() };
        match self.store.put_opts(&key, PutPayload::from(bytes), opts).await {
            Ok(_) => Ok(Written::Created),
            Err(object_store::Error::AlreadyExists { .. }) | Err(object_store::Error::Precondition { .. }) => Ok(Written::Existed),
            Err(e) => Err(self.error(&name, e)),
        }
    }

    /// Downloads several objects into `dir` concurrently (up to 8 at once); per name, the local
    /// file or the error.
    pub async fn download_many(self, names: Vec<String>, dir: PathBuf) -> Vec<Result<PathBuf, StoreError>> {
        futures::stream::iter(names.into_iter().map(|n| {
            let r = self.clone();
            let dest = dir.join(&n);
            async move { r.download_async(n, dest.clone()).await.map(|_| dest) }
        }))
        .buffered(8)
        .collect()
        .await
    }
}

/// The store's message without its request dump: the part before "Response body" / XML.
fn short(msg: &str) -> String {
    let cut = msg.find("<?xml").or_else(|| msg.find("response body")).unwrap_or(msg.len());
    one_line(&msg[..cut])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stores() -> Stores {
        Stores::new(StoreConfig::default()).unwrap()
    }

    #[test]
    fn urls_parse_into_locations_and_unknown_schemes_say_the_fix() {
        let s = stores();
        assert!(matches!(s.location("photos/").unwrap(), Location::Local(p) if p == Path::new("photos/")));
        assert!(matches!(s.location("file:///data/photos").unwrap(), Location::Local(p) if p == Path::new("/data/photos")));
        for u in ["s3://bucket/photos", "s3a://bucket/photos/", "gs://bucket/photos", "https://example.invalid/data/photos"] {
            let l = s.location(u).unwrap();
            assert!(l.is_remote() && l.display() == u.trim_end_matches('/'), "{u}");
        }
        let e = s.location("ftp://host/photos").unwrap_err().to_string();
        assert!(e.contains("ftp://host/photos") && e.contains("unknown scheme \"ftp\"") && e.contains("s3://"), "{e}");
        let e = s.location("s3:///photos").unwrap_err().to_string();
        assert!(e.contains("no bucket"), "{e}");
        let e = s.location("https://example.invalid/x").unwrap().check_writable("t").unwrap_err().to_string();
        assert!(e.contains("read-only"), "{e}");
    }

    #[test]
    fn local_creates_are_atomic_and_never_clobber() {
        let d = tempfile::tempdir().unwrap();
        let s = stores();
        let l = s.location(d.path().to_str().unwrap()).unwrap();
        l.check_writable("0-of-1").unwrap();
        assert_eq!(l.put("a.png", b"one".to_vec(), false).unwrap(), Written::Created);
        assert_eq!(l.put("a.png", b"two".to_vec(), false).unwrap(), Written::Existed);
        assert_eq!(std::fs::read(d.path().join("a.png")).unwrap(), b"one");
        assert_eq!(l.put("a.png", b"two".to_vec(), true).unwrap(), Written::Created);
        assert_eq!(std::fs::read(d.path().join("a.png")).unwrap(), b"two");
        let f = d.path().join(".x.tmp");
        std::fs::write(&f, b"file").unwrap();
        assert_eq!(l.put_file("b.png", &f, false).unwrap(), Written::Created);
        assert_eq!(l.put_file("b.png", &f, false).unwrap(), Written::Existed);
        // A symbolic link to a file lists as the file.
        #[cfg(unix)]
        {
            std::os::unix::fs::symlink(d.path().join("a.png"), d.path().join("c.png")).unwrap();
            assert_eq!(l.list(&["png"]).unwrap().iter().map(|e| e.name.as_str()).collect::<Vec<_>>(), ["a.png", "b.png", "c.png"]);
            std::fs::remove_file(d.path().join("c.png")).unwrap();
        }
        // Hidden temporaries are never listed; nothing else is left behind.
        assert_eq!(l.list(&["png"]).unwrap().iter().map(|e| e.name.as_str()).collect::<Vec<_>>(), ["a.png", "b.png"]);
        assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 3);
        let e = s.location("/proc/definitely/not/writable").unwrap().check_writable("t").unwrap_err().to_string();
        assert!(e.contains("not writable") && !e.contains('\n'), "{e}");
    }
}
