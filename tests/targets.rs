//! Host/target equality: every firmware under `targets/*/target.json`, for each configuration it
//! lists, is built (release, `CRN_FW_CONFIG=<config>`), booted under its QEMU command with a
//! timeout, and must print `DONE status=0`, exit 0 and report the same CRC32 for every stage
//! output as the host engine on the same weights and scene (`crn_harness::fixture`, seed 0).
//!
//! Without the QEMU binary of a target the test prints a loud `SKIPPED` to stderr and passes,
//! unless `CRN_REQUIRE_QEMU=1` (CI), which makes it fail. With a C compiler it builds the
//! instruction-counting plugin (`tools/qemu-plugin`) and loads it into targets whose manifest has
//! a `plugin` entry, for per-stage instruction counts.
//!
//! Results go to `<target dir>/crn-targets/<target>-<config>.json` (and the raw QEMU output
//! beside it) for `crn report targets`.

use std::collections::BTreeMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crn_core::pipeline::{Stage, StageRange};
use crn_harness::fixture::{fixture_with, host_crcs, parse_fw_config, precision_name};
use serde_json::{json, Value};

/// Seed of the embedded fixture (the firmware build scripts use the same).
const SEED: u64 = 0;

/// The workspace root.
fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("tests/ has a parent").to_path_buf()
}

/// The workspace's cargo target directory (`CARGO_TARGET_TMPDIR` is `<target dir>/tmp`).
fn target_dir() -> PathBuf {
    Path::new(env!("CARGO_TARGET_TMPDIR")).parent().expect("tmp dir has a parent").to_path_buf()
}

/// One `targets/<name>/target.json`.
#[derive(Debug)]
struct Manifest {
    dir: PathBuf,
    name: String,
    triple: String,
    configs: Vec<String>,
    qemu: Vec<String>,
    plugin: Vec<String>,
    timeout: Duration,
    /// The firmware runs from the raw images (`"start": "image"`) instead of the neck features.
    from_image: bool,
    /// Last stage per configuration (`"to": {"config": "stage"}`; default decode).
    to: BTreeMap<String, String>,
    /// The kernel-benchmark binary and its QEMU timeout (`"kernel_bench": {"bin", "timeout_s"}`).
    kernel_bench: Option<(String, Duration)>,
}

fn strings(v: &Value, key: &str, path: &Path) -> Vec<String> {
    match v.get(key) {
        None => Vec::new(),
        Some(Value::Array(a)) => a
            .iter()
            .map(|s| {
                s.as_str().unwrap_or_else(|| panic!("{}: {key} holds a non-string", path.display())).into()
            })
            .collect(),
        Some(_) => panic!("{}: {key} is not an array of strings", path.display()),
    }
}

fn read_manifest(path: &Path) -> Manifest {
    let text = fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let v: Value = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let field = |k: &str| {
        v.get(k)
            .and_then(Value::as_str)
            .unwrap_or_else(|| panic!("{}: missing string {k}", path.display()))
            .to_string()
    };
    let m = Manifest {
        dir: path.parent().expect("manifest in a directory").to_path_buf(),
        name: field("name"),
        triple: field("triple"),
        configs: strings(&v, "configs", path),
        qemu: strings(&v, "qemu", path),
        plugin: strings(&v, "plugin", path),
        timeout: Duration::from_secs(v.get("timeout_s").and_then(Value::as_u64).unwrap_or(120)),
        from_image: match v.get("start").and_then(Value::as_str) {
            None | Some("camera") => false,
            Some("image") => true,
            Some(other) => panic!("{}: start {other:?} is neither \"camera\" nor \"image\"", path.display()),
        },
        to: v
            .get("to")
            .and_then(Value::as_object)
            .map(|o| o.iter().filter_map(|(k, v)| Some((k.clone(), v.as_str()?.to_string()))).collect())
            .unwrap_or_default(),
        kernel_bench: v.get("kernel_bench").map(|k| {
            let bin = k.get("bin").and_then(Value::as_str);
            let bin = bin.unwrap_or_else(|| panic!("{}: kernel_bench without bin", path.display()));
            (bin.to_string(), Duration::from_secs(k.get("timeout_s").and_then(Value::as_u64).unwrap_or(60)))
        }),
    };
    assert!(!m.configs.is_empty(), "{}: no configs", path.display());
    assert!(!m.qemu.is_empty(), "{}: empty qemu command", path.display());
    assert!(m.qemu.iter().any(|a| a.contains("{elf}")), "{}: qemu command has no {{elf}}", path.display());
    m
}

fn manifests() -> Vec<Manifest> {
    let mut paths: Vec<PathBuf> = fs::read_dir(workspace().join("targets"))
        .expect("targets/ exists")
        .filter_map(|e| e.ok())
        .map(|e| e.path().join("target.json"))
        .filter(|p| p.is_file())
        .collect();
    paths.sort();
    paths.iter().map(|p| read_manifest(p)).collect()
}

/// `program` as found on `PATH` (or as given, when it has a slash).
fn which(program: &str) -> Option<PathBuf> {
    if program.contains('/') {
        return Path::new(program).is_file().then(|| PathBuf::from(program));
    }
    std::env::var_os("PATH")
        .iter()
        .flat_map(std::env::split_paths)
        .map(|d| d.join(program))
        .find(|p| p.is_file())
}

fn require_qemu() -> bool {
    std::env::var("CRN_REQUIRE_QEMU").is_ok_and(|v| v == "1")
}

/// Writes to the process's stderr directly: libtest captures `eprintln!` of passing tests, and
/// these lines must be seen.
fn say(text: &str) {
    let _ = writeln!(std::io::stderr(), "{text}");
}

fn skip_loudly(what: &str) {
    let bar = "!".repeat(78);
    say(&format!(
        "\n{bar}\n!!! SKIPPED: {what}\n!!! Install QEMU (see targets/README.md); CRN_REQUIRE_QEMU=1 makes this a failure.\n{bar}\n"
    ));
}

/// Builds `tools/qemu-plugin/crn_insns.c` into the target dir; `None` (with a warning) without
/// a C compiler or on a compile error.
fn build_plugin(out_dir: &Path) -> Option<PathBuf> {
    let src = workspace().join("tools/qemu-plugin/crn_insns.c");
    let so = out_dir.join("libcrn_insns.so");
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let out = Command::new(&cc)
        .args(["-shared", "-fPIC", "-O2", "-Wall", "-Wextra", "-Werror", "-o"])
        .arg(&so)
        .arg(&src)
        .output();
    match out {
        Ok(o) if o.status.success() => Some(so),
        Ok(o) => {
            say(&format!(
                "WARNING: building the QEMU plugin failed:\n{}",
                String::from_utf8_lossy(&o.stderr)
            ));
            None
        }
        Err(e) => {
            say(&format!("WARNING: no C compiler ({cc}: {e}): per-stage instruction counts not measured"));
            None
        }
    }
}

/// Builds the firmware of `m` for `config`; returns the ELF of binary `bin` (default: the
/// pipeline firmware, i.e. not the kernel benchmark).
fn build_firmware(m: &Manifest, config: &str, to: &str, bin: Option<&str>) -> Result<PathBuf, String> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let bench = m.kernel_bench.as_ref().map(|(b, _)| b.as_str());
    let out = Command::new(cargo)
        .current_dir(&m.dir)
        .args(["build", "--release", "--target", &m.triple, "--message-format=json-render-diagnostics"])
        .args(bin.map(|b| ["--bin", b]).into_iter().flatten())
        .env("CRN_FW_CONFIG", config)
        .env("CRN_FW_TO", to)
        .env("CARGO_TARGET_DIR", target_dir().join("crn-fw").join(&m.name))
        .env_remove("CARGO_BUILD_TARGET")
        .stdin(Stdio::null())
        .output()
        .map_err(|e| format!("running cargo: {e}"))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        let tail: Vec<&str> = err.lines().rev().take(40).collect();
        let tail: Vec<&str> = tail.into_iter().rev().collect();
        return Err(format!("firmware build failed ({}):\n{}", out.status, tail.join("\n")));
    }
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter(|v| v["reason"] == "compiler-artifact")
        .filter(|v| match (bin, v["target"]["name"].as_str()) {
            (Some(b), name) => name == Some(b),
            (None, name) => bench.is_none() || name != bench,
        })
        .filter_map(|v| v["executable"].as_str().map(PathBuf::from))
        .next_back()
        .ok_or_else(|| "the firmware build produced no executable".into())
}

/// What a run printed, parsed.
#[derive(Debug, Default)]
struct Protocol {
    banner: BTreeMap<String, String>,
    arena_bytes: Option<u64>,
    crcs: Vec<(String, u32)>,
    stack: Option<(u64, u64)>,
    done: Option<i64>,
    errors: Vec<String>,
    /// stage → (insns, calls)
    stages: BTreeMap<String, (Option<u64>, Option<u64>)>,
    insns_total: Option<u64>,
    malformed: Vec<String>,
}

/// `key=value` fields of a line.
fn fields<'a>(words: impl Iterator<Item = &'a str>) -> BTreeMap<&'a str, &'a str> {
    words.filter_map(|w| w.split_once('=')).collect()
}

fn num(v: Option<&&str>) -> Option<u64> {
    v.and_then(|s| s.parse().ok())
}

fn parse(text: &str) -> Protocol {
    let mut p = Protocol::default();
    for line in text.lines().map(str::trim_end) {
        let mut words = line.split_whitespace();
        let bad = |p: &mut Protocol| p.malformed.push(line.to_string());
        match words.next() {
            Some("CRN-FW") => {
                p.banner = fields(words).into_iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
            }
            Some("ARENA") => p.arena_bytes = num(fields(words).get("bytes")),
            Some("CRC") => match (words.next(), words.next().and_then(|c| u32::from_str_radix(c, 16).ok())) {
                (Some(name), Some(crc)) => p.crcs.push((name.to_string(), crc)),
                _ => bad(&mut p),
            },
            Some("STACK") => {
                let f = fields(words);
                match (num(f.get("used")), num(f.get("total"))) {
                    (Some(u), Some(t)) => p.stack = Some((u, t)),
                    _ => bad(&mut p),
                }
            }
            Some("STAGE") => match words.next() {
                Some(stage) => {
                    let f = fields(words);
                    p.stages.insert(stage.to_string(), (num(f.get("insns")), num(f.get("calls"))));
                }
                None => bad(&mut p),
            },
            Some("INSNS") => {
                if let Some(t) = num(fields(words).get("total")) {
                    p.insns_total = Some(t);
                }
            }
            Some("DONE") => p.done = fields(words).get("status").and_then(|s| s.parse().ok()),
            Some("ERROR") => p.errors.push(line["ERROR".len()..].trim().to_string()),
            _ => {}
        }
    }
    p
}

/// Sizes of the allocated sections of a little-endian ELF (32 or 64 bit), by name.
fn section_sizes(elf: &[u8]) -> BTreeMap<String, u64> {
    let mut sizes = BTreeMap::new();
    let rd = |off: usize, n: usize| -> Option<u64> {
        let b = elf.get(off..off + n)?;
        Some(b.iter().rev().fold(0u64, |acc, &x| acc << 8 | u64::from(x)))
    };
    let mut parse = || -> Option<()> {
        if elf.get(..4)? != b"\x7fELF" || *elf.get(5)? != 1 {
            return None;
        }
        let wide = *elf.get(4)? == 2;
        let (shoff, shentsize, shnum, shstrndx) = if wide {
            (rd(0x28, 8)?, rd(0x3a, 2)?, rd(0x3c, 2)?, rd(0x3e, 2)?)
        } else {
            (rd(0x20, 4)?, rd(0x2e, 2)?, rd(0x30, 2)?, rd(0x32, 2)?)
        };
        let header = |i: u64| (shoff + i * shentsize) as usize;
        // (name offset, flags, file offset, size) of section i
        let sh = |i: u64| -> Option<(u64, u64, u64, u64)> {
            let h = header(i);
            if wide {
                Some((rd(h, 4)?, rd(h + 8, 8)?, rd(h + 0x18, 8)?, rd(h + 0x20, 8)?))
            } else {
                Some((rd(h, 4)?, rd(h + 8, 4)?, rd(h + 0x10, 4)?, rd(h + 0x14, 4)?))
            }
        };
        let (_, _, strtab, _) = sh(shstrndx)?;
        for i in 0..shnum {
            let (name, flags, _, size) = sh(i)?;
            const SHF_ALLOC: u64 = 2;
            if flags & SHF_ALLOC == 0 {
                continue;
            }
            let start = (strtab + name) as usize;
            let end = start + elf.get(start..)?.iter().position(|&c| c == 0)?;
            let name = String::from_utf8_lossy(elf.get(start..end)?).into_owned();
            *sizes.entry(name).or_insert(0) += size;
        }
        Some(())
    };
    parse();
    sizes
}

/// Runs `cmd` with a deadline, stdout and stderr to files; returns (exit code, stdout, stderr,
/// wall seconds), exit code `None` when killed at the deadline.
fn run_with_timeout(
    cmd: &[String],
    timeout: Duration,
    log: &Path,
) -> Result<(Option<i32>, String, String, f64), String> {
    let out_path = log.with_extension("stdout");
    let err_path = log.with_extension("stderr");
    let out = fs::File::create(&out_path).map_err(|e| format!("{}: {e}", out_path.display()))?;
    let err = fs::File::create(&err_path).map_err(|e| format!("{}: {e}", err_path.display()))?;
    let start = Instant::now();
    let mut child = Command::new(&cmd[0])
        .args(&cmd[1..])
        .stdin(Stdio::null())
        .stdout(out)
        .stderr(err)
        .spawn()
        .map_err(|e| format!("starting {}: {e}", cmd[0]))?;
    let code = loop {
        match child.try_wait().map_err(|e| format!("waiting for {}: {e}", cmd[0]))? {
            Some(status) => break status.code(),
            None if start.elapsed() > timeout => {
                let _ = child.kill();
                let _ = child.wait();
                break None;
            }
            None => std::thread::sleep(Duration::from_millis(20)),
        }
    };
    let wall = start.elapsed().as_secs_f64();
    let read = |p: &Path| fs::read_to_string(p).unwrap_or_default();
    Ok((code, read(&out_path), read(&err_path), wall))
}

/// The manifest's QEMU command for `elf` (`{elf}`, `{plugin}`, `{plugin_out}` filled in), with
/// the plugin arguments when a plugin is available and the manifest has them; also the plugin's
/// report file `<results>/<stem>.insns.txt` (removed first) and whether the plugin is on.
fn qemu_command(
    m: &Manifest,
    elf: &Path,
    plugin: Option<&Path>,
    results: &Path,
    stem: &str,
) -> (Vec<String>, PathBuf, bool) {
    let plugin_out = results.join(format!("{stem}.insns.txt"));
    let _ = fs::remove_file(&plugin_out);
    let fill = |a: &String| {
        a.replace("{elf}", &elf.display().to_string())
            .replace("{plugin}", &plugin.map(|p| p.display().to_string()).unwrap_or_default())
            .replace("{plugin_out}", &plugin_out.display().to_string())
    };
    let mut cmd: Vec<String> = m.qemu.iter().map(fill).collect();
    let with_plugin = plugin.is_some() && !m.plugin.is_empty();
    if with_plugin {
        cmd.extend(m.plugin.iter().map(fill));
    }
    (cmd, plugin_out, with_plugin)
}

/// Builds, runs and checks one target/config; writes its JSON. Returns the failures.
fn check(m: &Manifest, config: &str, plugin: Option<&Path>, results: &Path) -> Vec<String> {
    let tag = format!("{}/{config}", m.name);
    let Some((cfg, precision)) = parse_fw_config(config) else {
        return vec![format!("{tag}: unknown configuration {config} (a name, optionally @f16 or @int8)")];
    };
    let to_name = m.to.get(config).map(String::as_str).unwrap_or("decode");
    let Some(to) = Stage::from_name(to_name) else {
        return vec![format!("{tag}: unknown last stage {to_name:?}")];
    };
    let from = if m.from_image { Stage::Image } else { Stage::Camera };
    let Ok(range) = StageRange::new(from, to) else {
        return vec![format!("{tag}: empty stage range {from:?}..{to:?}")];
    };
    let host: Vec<(String, u32)> = match host_crcs(&fixture_with(cfg, SEED, precision), range) {
        Ok(c) => c,
        Err(e) => return vec![format!("{tag}: host run failed: {e}")],
    };
    let elf = match build_firmware(m, config, to_name, None) {
        Ok(e) => e,
        Err(e) => return vec![format!("{tag}: {e}")],
    };
    let stem = format!("{}-{config}", m.name);
    let (cmd, plugin_out, with_plugin) = qemu_command(m, &elf, plugin, results, &stem);
    let (code, stdout, stderr, wall) = match run_with_timeout(&cmd, m.timeout, &results.join(&stem)) {
        Ok(r) => r,
        Err(e) => return vec![format!("{tag}: {e}")],
    };
    let report = fs::read_to_string(&plugin_out).unwrap_or_default();
    let mut proto = parse(&stdout);
    let insns = parse(&report);
    proto.stages.extend(insns.stages);
    proto.insns_total = insns.insns_total.or(proto.insns_total);

    let mut failures = Vec::new();
    let mut fail = |s: String| failures.push(format!("{tag}: {s}"));
    match code {
        Some(0) => {}
        Some(c) => fail(format!("QEMU exited with {c}")),
        None => fail(format!("QEMU killed after the {} s timeout", m.timeout.as_secs())),
    }
    for e in &proto.errors {
        fail(format!("firmware error: {e}"));
    }
    if proto.done != Some(0) {
        fail(format!("no `DONE status=0` (got {:?})", proto.done));
    }
    for (k, want) in
        [("target", m.name.as_str()), ("config", cfg.name), ("precision", precision_name(precision))]
    {
        if proto.banner.get(k).map(String::as_str) != Some(want) {
            fail(format!("banner {k}={:?}, expected {want}", proto.banner.get(k)));
        }
    }
    let arena = crn_core::plan::plan_for(cfg, precision).arena_bytes as u64;
    if proto.arena_bytes != Some(arena) {
        fail(format!("ARENA bytes={:?}, the plan says {arena}", proto.arena_bytes));
    }
    if proto.stack.is_none() {
        fail("no STACK line".into());
    }
    for m in &proto.malformed {
        fail(format!("malformed line {m:?}"));
    }
    let target_crcs: BTreeMap<&str, u32> = proto.crcs.iter().map(|(n, c)| (n.as_str(), *c)).collect();
    for (name, want) in &host {
        match target_crcs.get(name.as_str()) {
            Some(got) if got == want => {}
            Some(got) => fail(format!("CRC {name}: target {got:08x}, host {want:08x}")),
            None => fail(format!("CRC {name}: not printed by the target (host {want:08x})")),
        }
    }
    if proto.crcs.len() != host.len() {
        fail(format!("{} CRC lines, host has {} stage outputs", proto.crcs.len(), host.len()));
    }
    if with_plugin {
        // The stages the firmware ran.
        let ran = crn_core::pipeline::STAGES.iter().filter(|&&s| range.runs(s));
        for stage in ran.map(|s| s.name()).chain(["lut"]) {
            if !matches!(proto.stages.get(stage), Some((Some(_), _))) {
                fail(format!("plugin reported no instruction count for stage {stage}"));
            }
        }
    }
    if !failures.is_empty() {
        failures
            .push(format!("{tag}: command: {}\n--- stdout\n{stdout}\n--- stderr\n{stderr}", cmd.join(" ")));
    }

    let hex = |v: &[(String, u32)]| -> Value {
        v.iter()
            .map(|(n, c)| (n.clone(), Value::String(format!("{c:08x}"))))
            .collect::<serde_json::Map<_, _>>()
            .into()
    };
    let stages: serde_json::Map<String, Value> =
        proto.stages.iter().map(|(s, (i, c))| (s.clone(), json!({ "insns": i, "calls": c }))).collect();
    let elf_bytes = fs::read(&elf).unwrap_or_default();
    let result = json!({
        "target": m.name,
        "config": config,
        "triple": m.triple,
        "precision": proto.banner.get("precision"),
        "seed": SEED,
        "equal": failures.is_empty(),
        "exit_code": code,
        "qemu_wall_s": wall,
        "arena_bytes": proto.arena_bytes,
        "stack": proto.stack.map(|(u, t)| json!({ "used": u, "total": t })),
        "crcs": hex(&proto.crcs),
        "host_crcs": hex(&host),
        "stages": stages,
        "insns_total": proto.insns_total,
        "sections": section_sizes(&elf_bytes),
        "elf": elf.display().to_string(),
        "qemu": cmd,
        "failures": failures,
    });
    let path = results.join(format!("{stem}.json"));
    let text = serde_json::to_string_pretty(&result).expect("json");
    if let Err(e) = fs::write(&path, text + "\n") {
        failures.push(format!("{tag}: writing {}: {e}", path.display()));
    }
    let summary: Vec<String> =
        proto.stages.iter().filter_map(|(s, (i, _))| i.map(|i| format!("{s}={i}"))).collect();
    say(&format!(
        "{tag}: {} CRCs {}, stack {:?}, {wall:.1} s in QEMU, insns {}; {}",
        proto.crcs.len(),
        if failures.is_empty() { "equal to the host" } else { "CHECK FAILED" },
        proto.stack,
        if summary.is_empty() { "not measured".to_string() } else { summary.join(" ") },
        path.display()
    ));
    failures
}

#[test]
fn firmware_matches_host_bytes() {
    let manifests = manifests();
    assert!(!manifests.is_empty(), "no targets/*/target.json");
    let results = target_dir().join("crn-targets");
    fs::create_dir_all(&results).expect("create results dir");
    let mut plugin: Option<Option<PathBuf>> = None;
    let mut failures = Vec::new();
    for m in &manifests {
        if which(&m.qemu[0]).is_none() {
            let what = format!("{} not found — host/target equality NOT checked for {}", m.qemu[0], m.name);
            if require_qemu() {
                failures.push(format!("{what} (CRN_REQUIRE_QEMU=1)"));
            } else {
                skip_loudly(&what);
            }
            continue;
        }
        let plugin = if m.plugin.is_empty() {
            None
        } else {
            plugin.get_or_insert_with(|| build_plugin(&results)).as_deref()
        };
        if plugin.is_none() && !m.plugin.is_empty() && require_qemu() {
            failures.push(format!("{}: the QEMU instruction-count plugin could not be built", m.name));
        }
        for config in &m.configs {
            failures.extend(check(m, config, plugin, &results));
        }
    }
    assert!(failures.is_empty(), "host/target equality failed:\n{}", failures.join("\n"));
}

#[test]
fn protocol_parser_reads_every_line() {
    let text = "CRN-FW target=t config=tiny precision=f32\nARENA bytes=10\nCRC camera.depth 0000abcd\n\
                STACK used=8 total=64\nSTAGE camera insns=-\nDONE status=0\n";
    let p = parse(text);
    assert_eq!(p.banner.get("config").map(String::as_str), Some("tiny"));
    assert_eq!(p.arena_bytes, Some(10));
    assert_eq!(p.crcs, vec![("camera.depth".to_string(), 0xabcd)]);
    assert_eq!(p.stack, Some((8, 64)));
    assert_eq!(p.stages.get("camera"), Some(&(None, None)));
    assert_eq!(p.done, Some(0));
    assert!(p.malformed.is_empty() && p.errors.is_empty());
    let p = parse("ERROR arena too small\nCRC x zz\n");
    assert_eq!(p.errors, vec!["arena too small".to_string()]);
    assert_eq!(p.malformed.len(), 1);
}

#[test]
fn plugin_stage_names_follow_the_engine_stages() {
    // tools/qemu-plugin/crn_insns.c names marker indices (`Stage as u32`); it must list the
    // engine's stages in order, or per-stage instruction counts land under the wrong name.
    let src =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../tools/qemu-plugin/crn_insns.c"))
            .expect("plugin source");
    let line = src.lines().find(|l| l.contains("STAGE_NAMES[16] =")).expect("STAGE_NAMES");
    let names: Vec<&str> = line.split('"').skip(1).step_by(2).collect();
    let mut want: Vec<&str> = crn_core::pipeline::STAGES.iter().map(|s| s.name()).collect();
    want.push("lut");
    assert_eq!(names, want);
    // And every named stage is reported (lookup tables first).
    let order = src.lines().find(|l| l.contains("REPORT_ORDER[] =")).expect("REPORT_ORDER");
    let inner = order.split('{').nth(1).and_then(|r| r.split('}').next()).expect("REPORT_ORDER list");
    let reported: Vec<usize> = inner.split(',').map(|v| v.trim().parse().expect("index")).collect();
    let mut want: Vec<usize> = vec![15];
    want.extend(0..crn_core::pipeline::STAGES.len());
    assert_eq!(reported, want);
}

/// CRC32 of the host's specification output for the kernel benchmark layer `name`, on the data
/// of `seed` (`crn_core::kernels::bench`, the definition the firmware runs). The firmware's
/// `LAYER` fields must agree with that definition.
fn bench_host_crc(name: &str, f: &BTreeMap<&str, &str>) -> Result<u32, String> {
    use crn_core::kernels::bench::{bench_fill, BenchKind, BENCH_LAYERS};
    use crn_core::kernels::conv2d_i8::{conv2d_i8_spec, Conv2dI8Weights};
    use crn_core::kernels::linear_i8::linear_i8_spec;
    use crn_core::quant::Requant;
    let (_, kind) = *BENCH_LAYERS.iter().find(|(n, _)| *n == name).ok_or("not a benchmark layer")?;
    let field = |k: &str| f.get(k).and_then(|v| v.parse::<usize>().ok());
    let s = kind.sizes();
    let shape_ok = match kind {
        BenchKind::Conv { in_ch, out_ch, in_h, in_w, k, stride, pad } => [
            ("in_ch", in_ch),
            ("out_ch", out_ch),
            ("in_h", in_h),
            ("in_w", in_w),
            ("k", k),
            ("stride", stride),
            ("pad", pad),
        ]
        .iter()
        .all(|&(key, v)| field(key) == Some(v)),
        BenchKind::Linear { n_in, n_out } => field("n_in") == Some(n_in) && field("n_out") == Some(n_out),
    };
    if !shape_ok || field("macs") != Some(s.macs) {
        return Err(format!("LAYER fields {f:?} differ from the shared definition {kind:?}"));
    }
    let seed = field("seed").ok_or("LAYER without seed")? as u64;
    let (mut input, mut weight) = (vec![0i8; s.input], vec![0i8; s.weight]);
    let (mut bias, mut requant) = (vec![0i32; s.channels], vec![Requant::ZERO; s.channels]);
    bench_fill(seed, &mut input, &mut weight, &mut bias, &mut requant).map_err(|e| format!("{e:?}"))?;
    let mut out = vec![0i8; s.output];
    let r = match (kind.conv(), kind.linear()) {
        (Some(p), _) => {
            let w = Conv2dI8Weights { weight: &weight, bias: &bias, requant: &requant };
            conv2d_i8_spec(&p, &input, &w, &mut out)
        }
        (None, Some(p)) => linear_i8_spec(&p, &input, &weight, &bias, &requant, &mut out),
        (None, None) => return Err("neither conv nor linear".into()),
    };
    r.map_err(|e| format!("host spec: {e:?}"))?;
    let bytes: Vec<u8> = out.iter().map(|&b| b as u8).collect();
    Ok(crn_core::weights::blob::crc32(&bytes))
}

/// Builds and runs the kernel benchmark of `m`; returns the failures. Prints the
/// instructions-per-MAC table and writes it to `<results>/<target>-kernels.{md,json}`.
fn check_kernel_bench(
    m: &Manifest,
    bin: &str,
    timeout: Duration,
    plugin: Option<&Path>,
    results: &Path,
) -> Vec<String> {
    let tag = format!("{}/kernels", m.name);
    // The pipeline test's build environment, so the two builds share their artefacts.
    let config = &m.configs[0];
    let to = m.to.get(config).map(String::as_str).unwrap_or("decode");
    let elf = match build_firmware(m, config, to, Some(bin)) {
        Ok(e) => e,
        Err(e) => return vec![format!("{tag}: {e}")],
    };
    let stem = format!("{}-kernels", m.name);
    let (cmd, plugin_out, _) = qemu_command(m, &elf, plugin, results, &stem);
    let (code, stdout, stderr, wall) = match run_with_timeout(&cmd, timeout, &results.join(&stem)) {
        Ok(r) => r,
        Err(e) => return vec![format!("{tag}: {e}")],
    };
    let mut failures = Vec::new();
    let mut fail = |s: String| failures.push(format!("{tag}: {s}"));
    match code {
        Some(0) => {}
        Some(c) => fail(format!("QEMU exited with {c} (1: an output differs from the specification)")),
        None => fail(format!("QEMU killed after the {} s timeout", timeout.as_secs())),
    }
    let report = fs::read_to_string(&plugin_out).unwrap_or_default();
    let spans: BTreeMap<u64, u64> = report
        .lines()
        .filter_map(|l| {
            let mut w = l.split_whitespace();
            (w.next() == Some("SPAN")).then_some(())?;
            let id = w.next()?.parse().ok()?;
            Some((id, num(fields(w).get("insns"))?))
        })
        .collect();
    let mut empty_span = None;
    let mut done = None;
    // (layer, macs, host crc) and (layer, variant, span, crc, equal); a firmware that counts
    // its own instructions (AArch64: the PMU) prints them in the lines (`insns=`), the
    // Cortex-M7's come from the plugin's spans.
    let mut layers: Vec<(String, u64, Option<u32>)> = Vec::new();
    let mut runs: Vec<(String, String, u64, u32, bool)> = Vec::new();
    let mut own_counts: BTreeMap<u64, u64> = BTreeMap::new();
    let mut variants: Vec<String> = Vec::new();
    let mut checks: Vec<String> = Vec::new();
    for line in stdout.lines().map(str::trim_end) {
        let mut words = line.split_whitespace();
        match words.next() {
            Some("CRN-KERNELS") => {
                if let Some(v) = fields(words).get("variants") {
                    variants = v.split(',').map(str::to_string).collect();
                }
            }
            Some("SPAN-EMPTY") => {
                let f = fields(words);
                empty_span = num(f.get("span"));
                if let (Some(s), Some(i)) = (empty_span, num(f.get("insns"))) {
                    own_counts.insert(s, i);
                }
            }
            Some("LAYER") => {
                let name = words.next().unwrap_or("?").to_string();
                let f = fields(words);
                let host = bench_host_crc(&name, &f).map_err(|e| fail(format!("{name}: {e}"))).ok();
                layers.push((name, num(f.get("macs")).unwrap_or(0), host));
            }
            Some("RUN") => {
                let (name, variant) = (words.next().unwrap_or("?"), words.next().unwrap_or("?"));
                let f = fields(words);
                let crc = f.get("crc").and_then(|c| u32::from_str_radix(c, 16).ok());
                if let (Some(s), Some(i)) = (num(f.get("span")), num(f.get("insns"))) {
                    own_counts.insert(s, i);
                }
                match (num(f.get("span")), crc, f.get("equal")) {
                    (Some(s), Some(c), Some(e)) => runs.push((name.into(), variant.into(), s, c, *e == "1")),
                    _ => fail(format!("malformed line {line:?}")),
                }
            }
            Some("DONE") => done = fields(words).get("status").and_then(|s| s.parse::<i64>().ok()),
            Some("CHECK") => {
                let name = words.next().unwrap_or("?").to_string();
                let f = fields(words);
                if f.get("equal") != Some(&"1") {
                    fail(format!("check {name} failed on the target: {line}"));
                }
                checks.push(line.to_string());
            }
            Some("ERROR") => fail(format!("firmware error: {line}")),
            _ => {}
        }
    }
    if done != Some(0) {
        fail(format!("no `DONE status=0` (got {done:?})"));
    }
    if layers.is_empty() {
        fail("no LAYER lines".into());
    }
    let counted = plugin.is_some() || !own_counts.is_empty();
    let spans = if own_counts.is_empty() { spans } else { own_counts };
    let overhead = empty_span.and_then(|s| spans.get(&s).copied());
    if counted && overhead.is_none() {
        fail("no instruction count for the empty span".into());
    }
    if variants.is_empty() {
        variants = ["spec", "fast", "dsp", "dsp-portable"].map(str::to_string).to_vec();
    }
    let mut table = format!(
        "| layer | MACs | {} |\n|---|---:|{}\n",
        variants.join(" | "),
        "---:|".repeat(variants.len())
    );
    let mut rows = Vec::new();
    for (name, macs, host) in &layers {
        let mut cells = Vec::new();
        for variant in &variants {
            let variant = variant.as_str();
            let Some((_, _, span, crc, equal)) = runs.iter().find(|r| &r.0 == name && r.1 == variant) else {
                fail(format!("{name}: no RUN line for {variant}"));
                cells.push("—".to_string());
                continue;
            };
            if !equal {
                fail(format!("{name} {variant}: output differs from the specification on the target"));
            }
            if let Some(h) = host {
                if crc != h {
                    fail(format!("{name} {variant}: target CRC {crc:08x}, host specification {h:08x}"));
                }
            }
            let insns = spans.get(span).map(|i| i.saturating_sub(overhead.unwrap_or(0)));
            if counted && insns.is_none() {
                fail(format!("{name} {variant}: no instruction count for span {span}"));
            }
            rows.push(json!({ "layer": name, "variant": variant, "macs": macs, "insns": insns, "crc": format!("{crc:08x}") }));
            cells.push(match insns {
                Some(i) if *macs > 0 => format!("{:.2}", i as f64 / *macs as f64),
                _ => "not measured".into(),
            });
        }
        table.push_str(&format!("| {name} | {macs} | {} |\n", cells.join(" | ")));
    }
    let text = format!(
        "Instructions per MAC on {} (QEMU, executed instructions / (out·in·k²) MACs, the \
         empty span's {} instructions subtracted); all outputs byte-equal to the specification: {}\n\n{table}",
        m.name,
        overhead.map_or("not measured".into(), |o| o.to_string()),
        if failures.is_empty() { "yes" } else { "NO" }
    );
    let text =
        if checks.is_empty() { text } else { format!("{text}\nTarget checks: {}\n", checks.join("; ")) };
    say(&format!("{tag}: {wall:.1} s in QEMU\n{text}"));
    let _ = fs::write(results.join(format!("{stem}.md")), &text);
    let result = json!({
        "target": m.name, "equal": failures.is_empty(), "exit_code": code, "qemu_wall_s": wall,
        "marker_overhead_insns": overhead, "runs": rows, "checks": checks, "failures": failures,
    });
    let _ = fs::write(
        results.join(format!("{stem}.json")),
        serde_json::to_string_pretty(&result).expect("json") + "\n",
    );
    if !failures.is_empty() {
        failures
            .push(format!("{tag}: command: {}\n--- stdout\n{stdout}\n--- stderr\n{stderr}", cmd.join(" ")));
    }
    failures
}

/// The int8 kernels on the target: the DSP kernels (and the portable ones) are byte-equal to
/// the scalar specification on the target and to the host's specification; prints the
/// instructions per MAC (never asserted).
#[test]
fn kernel_bench_matches_spec_on_target() {
    let results = target_dir().join("crn-targets");
    fs::create_dir_all(&results).expect("create results dir");
    let mut failures = Vec::new();
    for m in manifests() {
        let Some((bin, timeout)) = m.kernel_bench.clone() else { continue };
        if which(&m.qemu[0]).is_none() {
            let what = format!("{} not found — kernel byte equality NOT checked for {}", m.qemu[0], m.name);
            if require_qemu() {
                failures.push(format!("{what} (CRN_REQUIRE_QEMU=1)"));
            } else {
                skip_loudly(&what);
            }
            continue;
        }
        // Its own copy of the plugin: the other test may be rebuilding the shared one.
        let dir = results.join("kernel-bench-plugin");
        fs::create_dir_all(&dir).expect("create plugin dir");
        let plugin = if m.plugin.is_empty() { None } else { build_plugin(&dir) };
        if plugin.is_none() && !m.plugin.is_empty() && require_qemu() {
            failures.push(format!("{}: the QEMU instruction-count plugin could not be built", m.name));
        }
        failures.extend(check_kernel_bench(&m, &bin, timeout, plugin.as_deref(), &results));
    }
    assert!(failures.is_empty(), "kernel benchmark failed:\n{}", failures.join("\n"));
}
