//! Deployment files in step with the server and the batch commands:
//!
//! - deploy/k8s/*.yaml validate against the Kubernetes schemas (PyPI `kubernetes-validate`,
//!   strict: unknown fields are errors) of 1.33 and of the newest version it ships; without
//!   python3, the package or PyYAML the test skips with a message (`FREESPACE_REQUIRE_K8S=1`, as
//!   scripts/test.sh sets it after installing the package, makes that a failure);
//! - the manifests agree with the code: probe paths are the server's routes, the preStop sleep and
//!   `FREESPACE_SHUTDOWN_GRACE` fit in `terminationGracePeriodSeconds`, ports and selectors line
//!   up, the init container fills the folder the server reads, every `FREESPACE_*` variable is one
//!   the binary reads, the Job's shard count is its `completions` and its `podFailurePolicy` uses
//!   the batch commands' exit codes;
//! - `podman kube play` runs the Deployment where podman and the image are there (skips otherwise);
//! - the image's scripts (docker/entrypoint.sh, docker/healthcheck.sh) with a stand-in binary and
//!   `curl`, and the Dockerfile's lines that must match them.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use serde_json::Value;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn read(rel: &str) -> String {
    std::fs::read_to_string(repo().join(rel)).unwrap_or_else(|e| panic!("{rel}: {e}"))
}

/// Validates every document of deploy/k8s/*.yaml and returns them by file name, or `None` (with
/// a SKIP line) when the validator cannot run here.
const VALIDATE: &str = r#"
import json, sys, glob, os
try:
    import yaml, kubernetes_validate
except ImportError as e:
    print(json.dumps({"skip": str(e)})); sys.exit(0)
versions = ["1.33.0", kubernetes_validate.latest_version()]
out, errors = {}, []
for path in sorted(glob.glob(os.path.join(sys.argv[1], "*.yaml"))):
    docs = [d for d in yaml.safe_load_all(open(path)) if d is not None]
    out[os.path.basename(path)] = docs
    for d in docs:
        for v in versions:
            try:
                kubernetes_validate.validate(d, v, strict=True)
            except Exception as e:
                at = ".".join(str(p) for p in getattr(e, "path", []))
                first = (str(e).splitlines() or [""])[0]
                errors.append(f"{os.path.basename(path)}: {d.get('kind')}/{d.get('metadata', {}).get('name')} against {v}: {at}: {first}")
print(json.dumps({"files": out, "errors": errors, "versions": versions}))
"#;

fn manifests(test: &str) -> Option<BTreeMap<String, Vec<Value>>> {
    let require = std::env::var("FREESPACE_REQUIRE_K8S").is_ok_and(|v| v == "1");
    let skip = |why: String| {
        assert!(!require, "{test}: FREESPACE_REQUIRE_K8S=1 but {why}");
        eprintln!("SKIP {test}: {why} (pip install kubernetes-validate)");
        None
    };
    let python = std::env::var("PYTHON").unwrap_or_else(|_| "python3".into());
    let out = match Command::new(&python)
        .args(["-c", VALIDATE])
        .arg(repo().join("deploy/k8s"))
        .output()
    {
        Ok(o) => o,
        Err(e) => return skip(format!("{python} cannot run: {e}")),
    };
    assert!(out.status.success(), "validator failed: {}", String::from_utf8_lossy(&out.stderr));
    let j: Value = serde_json::from_slice(&out.stdout).expect("validator JSON");
    if let Some(why) = j["skip"].as_str() {
        return skip(format!("the validator's Python modules are missing ({why})"));
    }
    let errors: Vec<&str> = j["errors"].as_array().expect("errors").iter().filter_map(Value::as_str).collect();
    assert!(errors.is_empty(), "deploy/k8s does not validate:\n{}", errors.join("\n"));
    println!("deploy/k8s validated against Kubernetes {}", j["versions"]);
    let files: BTreeMap<String, Vec<Value>> = serde_json::from_value(j["files"].clone()).expect("files");
    assert!(!files.is_empty(), "no manifests in deploy/k8s");
    Some(files)
}

/// The one document of `kind` across all files.
fn doc<'a>(files: &'a BTreeMap<String, Vec<Value>>, kind: &str) -> &'a Value {
    let all: Vec<&Value> = files.values().flatten().filter(|d| d["kind"] == kind).collect();
    assert_eq!(all.len(), 1, "expected one {kind} in deploy/k8s");
    all[0]
}

fn container<'a>(pod: &'a Value, list: &str, name: &str) -> &'a Value {
    pod[list]
        .as_array()
        .and_then(|cs| cs.iter().find(|c| c["name"] == name))
        .unwrap_or_else(|| panic!("no {list} entry named {name}"))
}

fn env<'a>(c: &'a Value, name: &str) -> Option<&'a str> {
    c["env"].as_array()?.iter().find(|e| e["name"] == name)?["value"].as_str()
}

fn args(c: &Value) -> Vec<&str> {
    c["args"].as_array().map(|a| a.iter().filter_map(Value::as_str).collect()).unwrap_or_default()
}

fn mount<'a>(c: &'a Value, path: &str) -> Option<&'a Value> {
    c["volumeMounts"].as_array()?.iter().find(|m| m["mountPath"] == path)
}

/// The init container `models` runs `models install --from A --models B --offline` into a
/// writable mount B, which `main` reads through `FREESPACE_MODELS`.
fn check_models_init(pod: &Value, main: &Value, what: &str) {
    let init = container(pod, "initContainers", "models");
    let a = args(init);
    assert_eq!(a.get(..2), Some(&["models", "install"][..]), "{what}: init args {a:?}");
    let flag = |f: &str| a.iter().position(|x| *x == f).and_then(|i| a.get(i + 1)).copied();
    let (from, to) = (flag("--from").expect("--from"), flag("--models").expect("--models"));
    assert!(a.contains(&"--offline"), "{what}: the import must not wait for the hub: {a:?}");
    assert!(mount(init, from).is_some(), "{what}: --from {from} is not mounted");
    let dst = mount(init, to).unwrap_or_else(|| panic!("{what}: --models {to} is not mounted"));
    assert_ne!(dst["readOnly"], true, "{what}: the init container cannot write {to}");
    assert_eq!(env(main, "FREESPACE_MODELS"), Some(to), "{what}: the main container reads another folder");
    let m = mount(main, to).unwrap_or_else(|| panic!("{what}: {to} not mounted in the main container"));
    assert_eq!(m["name"], dst["name"], "{what}: not the same volume");
}

/// Every `FREESPACE_*` variable the manifests set is one the code reads.
fn check_env_names(files: &BTreeMap<String, Vec<Value>>) {
    let mut sources = String::new();
    for dir in ["cli/src", "cli/src/cmd", "batch/src", "labeller/src", "labeller/src/models"] {
        let Ok(rd) = std::fs::read_dir(repo().join(dir)) else { continue };
        for e in rd.flatten() {
            if e.path().extension().is_some_and(|x| x == "rs") {
                sources += &std::fs::read_to_string(e.path()).unwrap_or_default();
            }
        }
    }
    let text = serde_json::to_string(files).expect("json");
    let mut names: Vec<&str> = text
        .match_indices("\"FREESPACE_")
        .map(|(i, _)| &text[i + 1..])
        .map(|s| &s[..s.find('"').unwrap_or(s.len())])
        .collect();
    names.sort();
    names.dedup();
    assert!(!names.is_empty());
    for n in names {
        assert!(sources.contains(&format!("\"{n}\"")), "{n} is set in deploy/k8s but no source file reads it");
    }
}

/// `pub const NAME: i32 = N;` of batch/src/lib.rs (the batch commands' exit codes).
fn exit_code(name: &str) -> i64 {
    let src = read("batch/src/lib.rs");
    let key = format!("pub const {name}: i32 = ");
    let at = src.find(&key).unwrap_or_else(|| panic!("{key} not in batch/src/lib.rs")) + key.len();
    src[at..src[at..].find(';').expect(";") + at].trim().parse().expect("exit code")
}

#[test]
fn k8s_manifests_validate_and_agree_with_the_server() {
    let Some(files) = manifests("k8s_manifests_validate_and_agree_with_the_server") else { return };
    check_env_names(&files);
    let routes = read("server/src/http/mod.rs");
    let d = doc(&files, "Deployment");
    let pod = &d["spec"]["template"]["spec"];
    let labels = &d["spec"]["template"]["metadata"]["labels"];
    assert_eq!(&d["spec"]["selector"]["matchLabels"], labels, "the Deployment selects other pods");
    let serve = container(pod, "containers", "serve");
    assert_eq!(args(serve).first(), Some(&"serve"));
    // The port: FREESPACE_ADDR's, the container's named port, the Service's target.
    let addr = env(serve, "FREESPACE_ADDR").expect("FREESPACE_ADDR");
    let port: u64 = addr.rsplit(':').next().and_then(|p| p.parse().ok()).expect("port");
    let ports = serve["ports"].as_array().expect("ports");
    let http = ports.iter().find(|p| p["name"] == "http").expect("a port named http");
    assert_eq!(http["containerPort"].as_u64(), Some(port), "containerPort != FREESPACE_ADDR {addr}");
    for (probe, path) in [("livenessProbe", "/healthz"), ("readinessProbe", "/readyz"), ("startupProbe", "/healthz")] {
        let g = &serve[probe]["httpGet"];
        assert_eq!(g["path"], path, "{probe}");
        assert_eq!(g["port"], "http", "{probe}");
        assert!(routes.contains(&format!(".route(\"{path}\"")), "{path} is not a server route");
    }
    // Drain: preStop sleep, then SIGTERM and --shutdown-grace, all before SIGKILL.
    let pre: Vec<&str> = serve["lifecycle"]["preStop"]["exec"]["command"]
        .as_array()
        .map(|a| a.iter().filter_map(Value::as_str).collect())
        .unwrap_or_default();
    assert_eq!(pre.first(), Some(&"sleep"), "preStop {pre:?}");
    let sleep: f64 = pre.get(1).and_then(|s| s.parse().ok()).expect("preStop sleep seconds");
    let grace: f64 = env(serve, "FREESPACE_SHUTDOWN_GRACE").and_then(|s| s.parse().ok()).expect("FREESPACE_SHUTDOWN_GRACE");
    let kill = pod["terminationGracePeriodSeconds"].as_f64().expect("terminationGracePeriodSeconds");
    assert!(sleep >= 1.0, "preStop sleep {sleep} s leaves no time to leave the endpoints");
    assert!(sleep + grace + 5.0 <= kill, "preStop {sleep} s + grace {grace} s + 5 s margin > terminationGracePeriodSeconds {kill}");
    check_models_init(pod, serve, "Deployment");
    // Service, HPA, PDB point at these pods.
    let svc = doc(&files, "Service");
    for (k, v) in svc["spec"]["selector"].as_object().expect("selector") {
        assert_eq!(&labels[k], v, "the Service selects {k}={v}, the pods have {}", labels[k]);
    }
    assert!(svc["spec"]["ports"].as_array().expect("ports").iter().any(|p| p["targetPort"] == "http"));
    let hpa = doc(&files, "HorizontalPodAutoscaler");
    assert_eq!(hpa["spec"]["scaleTargetRef"]["kind"], "Deployment");
    assert_eq!(hpa["spec"]["scaleTargetRef"]["name"], d["metadata"]["name"]);
    let min = hpa["spec"]["minReplicas"].as_u64().expect("minReplicas");
    let pdb = doc(&files, "PodDisruptionBudget");
    assert_eq!(pdb["spec"]["selector"]["matchLabels"], d["spec"]["selector"]["matchLabels"]);
    let unavailable = pdb["spec"]["maxUnavailable"].as_u64().expect("maxUnavailable");
    assert!(unavailable < min, "the PDB lets all {min} minimum replicas go at once");
}

#[test]
fn k8s_label_job_shards_by_index_and_fails_by_exit_code() {
    let Some(files) = manifests("k8s_label_job_shards_by_index_and_fails_by_exit_code") else { return };
    let j = doc(&files, "Job");
    let spec = &j["spec"];
    assert_eq!(spec["completionMode"], "Indexed");
    let pod = &spec["template"]["spec"];
    assert_eq!(pod["restartPolicy"], "Never", "podFailurePolicy needs restartPolicy Never");
    assert!(spec["backoffLimitPerIndex"].as_u64().is_some(), "backoffLimitPerIndex");
    let label = container(pod, "containers", "label");
    assert_eq!(args(label).first(), Some(&"label"));
    assert!(args(label).contains(&"--out"));
    let completions = spec["completions"].as_u64().expect("completions").to_string();
    assert_eq!(env(label, "FREESPACE_SHARD_COUNT"), Some(completions.as_str()), "FREESPACE_SHARD_COUNT != completions");
    check_models_init(pod, label, "Job");
    let rules = spec["podFailurePolicy"]["rules"].as_array().expect("rules");
    let on_code = |action: &str| -> Vec<i64> {
        rules
            .iter()
            .filter(|r| r["action"] == action && r["onExitCodes"]["containerName"] == "label")
            .flat_map(|r| r["onExitCodes"]["values"].as_array().cloned().unwrap_or_default())
            .filter_map(|v| v.as_i64())
            .collect()
    };
    assert_eq!(on_code("FailJob"), vec![exit_code("USAGE")], "a usage error fails the Job");
    assert_eq!(on_code("FailIndex"), vec![exit_code("ITEMS_FAILED")], "bad items fail their index");
    let transient = exit_code("TRANSIENT");
    assert!(
        rules.iter().all(|r| !r["onExitCodes"]["values"].as_array().is_some_and(|v| v.iter().any(|x| x.as_i64() == Some(transient)))),
        "exit {transient} (storage trouble) must be retried: no rule may catch it"
    );
    assert!(
        rules.iter().any(|r| r["action"] == "Ignore" && r["onPodConditions"][0]["type"] == "DisruptionTarget"),
        "evictions must not count against the index"
    );
}

/// `podman kube play` of the Deployment (replicas 1, its Service beside it): the pod's server
/// answers its health check. Skips without podman or without the image (`podman build -t
/// freespace .`, about 40 minutes on 2 cores).
#[test]
fn podman_kube_play_runs_the_deployment() {
    let test = "podman_kube_play_runs_the_deployment";
    if Command::new("podman").arg("--version").stdout(Stdio::null()).stderr(Stdio::null()).status().is_err() {
        eprintln!("SKIP {test}: podman is not installed (apt-get install podman)");
        return;
    }
    let image = std::env::var("FREESPACE_IMAGE").unwrap_or_else(|_| "freespace:latest".into());
    let exists = Command::new("podman").args(["image", "exists", &image]).status().is_ok_and(|s| s.success());
    if !exists {
        eprintln!("SKIP {test}: no image {image} (podman build -t freespace . ; FREESPACE_IMAGE names another)");
        return;
    }
    let yaml = read("deploy/k8s/serve-deployment.yaml").replace("replicas: 2", "replicas: 1").replace("freespace:latest", &image);
    let dir = tempfile::tempdir().expect("tmp");
    let play = dir.path().join("play.yaml");
    std::fs::write(&play, yaml).expect("write");
    let out = Command::new("podman").args(["kube", "play", "--replace"]).arg(&play).output().expect("podman");
    let down = || {
        let _ = Command::new("podman").args(["kube", "down"]).arg(&play).output();
    };
    if !out.status.success() {
        down();
        panic!("podman kube play failed:\n{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    }
    // The server container is <pod>-serve; its health check is the image's own script.
    let ctr = "freespace-pod-serve";
    let t0 = std::time::Instant::now();
    let healthy = loop {
        let st = Command::new("podman")
            .args(["exec", ctr, "/usr/local/bin/freespace-healthcheck"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status();
        if st.is_ok_and(|s| s.success()) {
            break true;
        }
        if t0.elapsed() > std::time::Duration::from_secs(600) {
            break false;
        }
        std::thread::sleep(std::time::Duration::from_millis(500));
    };
    let logs = Command::new("podman").args(["logs", "--tail", "20", ctr]).output();
    down();
    let logs = logs.map(|o| String::from_utf8_lossy(&o.stderr).to_string()).unwrap_or_default();
    assert!(healthy, "{ctr} not healthy within 600 s; its last log lines:\n{logs}");
}

// ---- the image's scripts ------------------------------------------------------------------

/// A stand-in for the binary (or `curl`): appends its arguments, one call per line, to `log`.
fn stand_in(dir: &Path, name: &str, log: &Path) -> PathBuf {
    use std::os::unix::fs::PermissionsExt;
    let p = dir.join(name);
    std::fs::write(&p, format!("#!/bin/sh\necho \"$*\" >> '{}'\n", log.display())).expect("write");
    std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o755)).expect("chmod");
    p
}

fn calls(log: &Path) -> Vec<String> {
    std::fs::read_to_string(log).unwrap_or_default().lines().map(str::to_string).collect()
}

#[test]
fn the_healthcheck_probes_the_port_of_freespace_addr() {
    let dir = tempfile::tempdir().expect("tmp");
    let log = dir.path().join("curl.log");
    stand_in(dir.path(), "curl", &log);
    let path = format!("{}:{}", dir.path().display(), std::env::var("PATH").unwrap_or_default());
    let script = repo().join("docker/healthcheck.sh");
    for (addr, url) in [
        (Some("0.0.0.0:8080"), "http://127.0.0.1:8080/healthz"),
        (Some("0.0.0.0:9000"), "http://127.0.0.1:9000/healthz"),
        (Some("10.1.2.3:81"), "http://10.1.2.3:81/healthz"),
        (Some("[::]:8443"), "http://[::1]:8443/healthz"),
        (None, "http://127.0.0.1:8080/healthz"),
    ] {
        let _ = std::fs::remove_file(&log);
        let mut c = Command::new("sh");
        c.arg(&script).env("PATH", &path).env_remove("FREESPACE_ADDR");
        if let Some(a) = addr {
            c.env("FREESPACE_ADDR", a);
        }
        assert!(c.status().expect("sh").success(), "{addr:?}");
        let got = calls(&log);
        assert_eq!(got.len(), 1, "{addr:?}: {got:?}");
        assert!(got[0].ends_with(url) && got[0].contains("-f"), "FREESPACE_ADDR {addr:?}: curl {}", got[0]);
    }
}

fn entrypoint(models: &Path, bin: &Path, args: &[&str]) -> Command {
    let mut c = Command::new("sh");
    c.arg(repo().join("docker/entrypoint.sh"))
        .args(args)
        .env("FREESPACE_BIN", bin)
        .env("FREESPACE_MODELS", models);
    c
}

const RAW: [&str; 3] = ["pydnet_pp_indoor.onnx", "deeplabv3_mnv2_ade20k.onnx", "efficientnet_lite0_features.onnx"];

#[test]
fn the_entrypoint_imports_a_folder_of_onnx_files_once_and_passes_the_rest_through() {
    let dir = tempfile::tempdir().expect("tmp");
    let log = dir.path().join("calls.log");
    let bin = stand_in(dir.path(), "freespace", &log);
    let models = dir.path().join("models");
    std::fs::create_dir_all(models.join("pydnet_indoor")).expect("mkdir");
    let m = models.display().to_string();
    let serve = "serve --web /opt/freespace/web";
    // Model folders only: straight to the binary.
    std::fs::write(models.join("pydnet_indoor/manifest.toml"), "").expect("write");
    assert!(entrypoint(&models, &bin, &["serve", "--web", "/opt/freespace/web"]).status().expect("sh").success());
    assert_eq!(calls(&log), vec![serve.to_string()]);
    // Raw ONNX files: imported into the same folder, then served.
    let _ = std::fs::remove_file(&log);
    for f in RAW {
        std::fs::write(models.join(f), "onnx").expect("write");
    }
    let out = entrypoint(&models, &bin, &["serve", "--web", "/opt/freespace/web"]).output().expect("sh");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let install = format!("models install --from {m} --models {m} --offline");
    assert_eq!(calls(&log), vec![install.clone(), serve.to_string()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(RAW.iter().all(|f| err.contains(f)), "the import names its files: {err}");
    // Imported (every model folder newer than its file): no second import.
    let _ = std::fs::remove_file(&log);
    for folder in ["pydnet_indoor", "deeplabv3_ade20k", "efficientnet_lite0"] {
        std::fs::create_dir_all(models.join(folder)).expect("mkdir");
        let manifest = models.join(folder).join("manifest.toml");
        std::fs::write(&manifest, "").expect("write");
        let later = std::time::SystemTime::now() + std::time::Duration::from_secs(60);
        std::fs::File::options().write(true).open(&manifest).and_then(|f| f.set_modified(later)).expect("mtime");
    }
    assert!(entrypoint(&models, &bin, &["serve"]).status().expect("sh").success());
    assert_eq!(calls(&log), vec!["serve".to_string()]);
    // `models …` runs as given.
    let _ = std::fs::remove_file(&log);
    std::fs::write(models.join(RAW[0]), "newer onnx").expect("write");
    std::fs::File::options()
        .write(true)
        .open(models.join(RAW[0]))
        .and_then(|f| f.set_modified(std::time::SystemTime::now() + std::time::Duration::from_secs(120)))
        .expect("mtime");
    assert!(entrypoint(&models, &bin, &["models", "check"]).status().expect("sh").success());
    assert_eq!(calls(&log), vec!["models check".to_string()]);
    // A file newer than its folder is imported again.
    let _ = std::fs::remove_file(&log);
    assert!(entrypoint(&models, &bin, &["serve"]).status().expect("sh").success());
    assert_eq!(calls(&log), vec![install, "serve".to_string()]);
}

#[test]
fn the_entrypoint_refuses_an_unwritable_folder_of_onnx_files_in_one_line() {
    let test = "the_entrypoint_refuses_an_unwritable_folder_of_onnx_files_in_one_line";
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().expect("tmp");
    std::fs::set_permissions(dir.path(), std::fs::Permissions::from_mode(0o755)).expect("chmod");
    let log = dir.path().join("calls.log");
    let bin = stand_in(dir.path(), "freespace", &log);
    let models = dir.path().join("models");
    std::fs::create_dir_all(&models).expect("mkdir");
    std::fs::write(models.join(RAW[1]), "onnx").expect("write");
    std::fs::set_permissions(&models, std::fs::Permissions::from_mode(0o555)).expect("chmod");
    // As root every folder is writable: run the script as `nobody` (setpriv, util-linux).
    let root = Command::new("id").arg("-u").output().is_ok_and(|o| o.stdout.starts_with(b"0\n"));
    let mut c = if root {
        if Command::new("setpriv").arg("--version").stdout(Stdio::null()).status().is_err() {
            eprintln!("SKIP {test}: running as root without setpriv to drop to another user");
            return;
        }
        let mut c = Command::new("setpriv");
        c.args(["--reuid=65534", "--regid=65534", "--clear-groups", "sh"]);
        c
    } else {
        Command::new("sh")
    };
    let out = c
        .arg(repo().join("docker/entrypoint.sh"))
        .args(["serve"])
        .env("FREESPACE_BIN", &bin)
        .env("FREESPACE_MODELS", &models)
        .output()
        .expect("sh");
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    assert!(calls(&log).is_empty(), "the binary ran: {:?}", calls(&log));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim_end().lines().count(), 1, "not one line: {err}");
    let m = models.display().to_string();
    assert!(
        err.starts_with("freespace: error: ") && err.contains(RAW[1]) && err.contains(&format!("models install --from {m} --models {m} --offline")),
        "{err}"
    );
}

/// The Dockerfile's lines that the scripts and the README depend on.
#[test]
fn the_dockerfile_matches_its_scripts() {
    use std::os::unix::fs::PermissionsExt;
    let df = read("Dockerfile");
    let lines: Vec<&str> = df.lines().filter(|l| !l.trim_start().starts_with('#')).collect();
    // Stages, in order, with their lines.
    let mut stages: Vec<(String, Vec<&str>)> = Vec::new();
    for l in &lines {
        if let Some(rest) = l.strip_prefix("FROM ") {
            stages.push((rest.rsplit(' ').next().unwrap_or("").to_string(), Vec::new()));
        } else if let Some(s) = stages.last_mut() {
            s.1.push(l);
        }
    }
    let stage = |name: &str| &stages.iter().find(|s| s.0 == name).unwrap_or_else(|| panic!("no stage {name}")).1;
    // Only the `context` stage copies the whole context, and it drops docker/models' files, so
    // adding a model does not change what the build stage copies; the models stage copies them.
    let whole: Vec<&String> = stages.iter().filter(|s| s.1.iter().any(|l| l.starts_with("COPY . "))).map(|s| &s.0).collect();
    assert_eq!(whole, vec!["context"], "COPY . outside the context stage");
    assert!(stage("context").iter().any(|l| l.contains("docker/models") && l.contains("rm -rf")));
    assert!(stage("build").iter().any(|l| l.starts_with("COPY --from=context ")));
    assert!(stage("models").iter().any(|l| l.starts_with("COPY docker/models/ ")));
    let runtime = stage("runtime");
    for (script, installed) in [
        ("docker/entrypoint.sh", "/usr/local/bin/freespace-entrypoint"),
        ("docker/healthcheck.sh", "/usr/local/bin/freespace-healthcheck"),
    ] {
        assert!(runtime.iter().any(|l| *l == format!("COPY {script} {installed}")), "{script} not copied to {installed}");
        let mode = std::fs::metadata(repo().join(script)).expect(script).permissions().mode();
        assert!(mode & 0o111 == 0o111, "{script} is not executable ({mode:o}): COPY keeps the mode");
    }
    assert!(runtime.iter().any(|l| l.starts_with("HEALTHCHECK ") && l.contains("\"/usr/local/bin/freespace-healthcheck\"")));
    assert!(runtime.iter().any(|l| l.starts_with("ENTRYPOINT [\"/usr/local/bin/freespace-entrypoint\"]")));
    // EXPOSE is the port of FREESPACE_ADDR.
    let env = runtime.iter().find(|l| l.starts_with("ENV ") && l.contains("FREESPACE_ADDR=")).expect("ENV FREESPACE_ADDR");
    let addr = env.split_whitespace().find_map(|w| w.strip_prefix("FREESPACE_ADDR=")).expect("addr");
    let port = addr.rsplit(':').next().expect("port");
    assert!(runtime.iter().any(|l| *l == format!("EXPOSE {port}")), "EXPOSE is not FREESPACE_ADDR's port {port}");
}
