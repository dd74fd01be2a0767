//! The stable-Rust fuzz harness shared by `runtime/tests/fuzz_readers.rs` and
//! `data/tests/fuzz_episode.rs` (docs/fuzzing.md): a deterministic mutator (seeded
//! SplitMix64) of valid seed files, and a driver that runs every case under
//! `catch_unwind` on a worker thread watched for hangs.
//!
//! By default each target runs a small fixed number of cases (part of `cargo test`).
//! `HDVPD_FUZZ_SECONDS=N` runs each target for N seconds instead, `HDVPD_FUZZ_SEED`
//! changes the seed, `HDVPD_FUZZ_SAVE=DIR` saves the first input of every new error
//! class (and any input that panicked) under `DIR/TARGET/`, `HDVPD_FUZZ_CASE=I`
//! replays case I alone.

#![allow(dead_code)]

use std::collections::BTreeMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use hdvpd_runtime::rng::SplitMix64;

/// Interesting 8-bit values.
const BYTES: [u8; 9] = [0, 1, 0x7F, 0x80, 0xFF, 0xFE, 0x20, b'0', b'9'];
/// Interesting 32-bit values (little-endian when written).
const WORDS: [u32; 10] = [
    0,
    1,
    0x7FFF_FFFF,
    0x8000_0000,
    u32::MAX,
    u32::MAX - 1,
    0x7FC0_0000, // f32 NaN
    0x7F80_0000, // f32 +inf
    0xFF80_0000, // f32 -inf
    0x0000_0001, // f32 denormal
];
/// Interesting 64-bit values.
const QUADS: [u64; 6] = [
    0,
    u64::MAX,
    u64::MAX / 2,
    1 << 32,
    1 << 40,
    0x7FF8_0000_0000_0000,
];
/// Text snippets spliced into JSON and safetensors headers.
const TOKENS: [&str; 22] = [
    "0",
    "-1",
    "1e309",
    "-1e309",
    "1e38",
    "3.5e38",
    "NaN",
    "Infinity",
    "18446744073709551615",
    "18446744073709551616",
    "4294967295",
    "9007199254740993",
    "null",
    "[]",
    "{}",
    "[[[0,0,0]]]",
    "\"\"",
    "\"../../etc/passwd\"",
    "\"/dev/zero\"",
    ",",
    "]",
    "}",
];
/// Interesting f32 values for states.
pub const FLOATS: [f32; 12] = [
    f32::NAN,
    f32::INFINITY,
    f32::NEG_INFINITY,
    f32::MAX,
    f32::MIN,
    f32::MIN_POSITIVE,
    1e-45,
    0.0,
    -0.0,
    1e4,
    1.0001e4,
    -1e30,
];

pub struct Mutator {
    pub rng: SplitMix64,
}

impl Mutator {
    pub fn new(seed: u64) -> Self {
        Mutator {
            rng: SplitMix64::new(seed),
        }
    }

    pub fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            self.rng.below(n)
        }
    }

    pub fn chance(&mut self, one_in: usize) -> bool {
        self.below(one_in) == 0
    }

    pub fn pick<T: Copy>(&mut self, xs: &[T]) -> T {
        xs[self.below(xs.len())]
    }

    /// An interesting or random f32.
    pub fn float(&mut self) -> f32 {
        match self.below(3) {
            0 => self.pick(&FLOATS),
            1 => f32::from_bits(self.rng.next_u64() as u32),
            // Plausible values (the reader must go past its checks).
            _ => (self.rng.next_f64() * 4.0 - 2.0) as f32,
        }
    }

    /// 1..=4 byte-level mutations of `seed`.
    pub fn bytes(&mut self, seed: &[u8]) -> Vec<u8> {
        let mut v = seed.to_vec();
        for _ in 0..1 + self.below(4) {
            self.byte_op(&mut v);
        }
        v
    }

    fn byte_op(&mut self, v: &mut Vec<u8>) {
        let len = v.len();
        match self.below(10) {
            0 if len > 0 => {
                let i = self.below(len);
                v[i] ^= 1 << self.below(8);
            }
            1 if len > 0 => {
                let i = self.below(len);
                v[i] = self.pick(&BYTES);
            }
            2 if len >= 4 => {
                let i = self.below(len - 3);
                let w = self.pick(&WORDS).to_le_bytes();
                v[i..i + 4].copy_from_slice(&w);
            }
            3 if len >= 8 => {
                let i = self.below(len - 7);
                let w = self.pick(&QUADS).to_le_bytes();
                v[i..i + 8].copy_from_slice(&w);
            }
            4 => {
                // Truncate, often close to the end or at the very start.
                let cut = if self.chance(2) {
                    self.below(len.min(256) + 1)
                } else {
                    self.below(len + 1)
                };
                v.truncate(cut);
            }
            5 => {
                let n = 1 + self.below(64);
                let fill = self.rng.next_u64() as u8;
                let random = self.chance(2);
                for _ in 0..n {
                    let b = if random {
                        self.rng.next_u64() as u8
                    } else {
                        fill
                    };
                    v.push(b);
                }
            }
            6 if len > 0 => {
                // Duplicate a chunk in place.
                let a = self.below(len);
                let n = 1 + self.below((len - a).min(256));
                let chunk = v[a..a + n].to_vec();
                let at = self.below(len + 1);
                v.splice(at..at, chunk);
            }
            7 if len > 0 => {
                let a = self.below(len);
                let n = 1 + self.below((len - a).min(256));
                v.drain(a..a + n);
            }
            8 => {
                let t = self.pick(&TOKENS).as_bytes().to_vec();
                let at = self.below(len + 1);
                v.splice(at..at, t);
            }
            _ if len > 0 => {
                // Random bytes over a random span.
                let a = self.below(len);
                let n = 1 + self.below((len - a).min(16));
                for b in &mut v[a..a + n] {
                    *b = self.rng.next_u64() as u8;
                }
            }
            _ => v.push(0),
        }
    }

    /// Text-aware mutation of JSON: numbers replaced by interesting tokens, arrays
    /// shortened or grown, plus byte-level mutations.
    pub fn json_text(&mut self, text: &str) -> Vec<u8> {
        if self.chance(3) {
            return self.bytes(text.as_bytes());
        }
        let mut value: serde_json::Value = match serde_json::from_str(text) {
            Ok(v) => v,
            Err(_) => return self.bytes(text.as_bytes()),
        };
        for _ in 0..1 + self.below(3) {
            self.json_value(&mut value, 0);
        }
        let mut out = serde_json::to_string(&value).unwrap().into_bytes();
        if self.chance(3) {
            // Non-JSON number forms serde_json must refuse or saturate.
            let t = self.pick(&TOKENS);
            if let Some(i) = find_digit(&out, self.below(out.len().max(1))) {
                let end = i + out[i..]
                    .iter()
                    .take_while(|b| b.is_ascii_digit() || **b == b'.' || **b == b'e')
                    .count();
                out.splice(i..end, t.bytes());
            }
        }
        out
    }

    /// Mutates one random node of a JSON value (depth-first walk with random turns).
    pub fn json_value(&mut self, v: &mut serde_json::Value, depth: usize) {
        use serde_json::Value;
        let descend = depth < 12 && self.below(4) != 0;
        match v {
            Value::Array(a) if descend && !a.is_empty() => {
                let i = self.below(a.len());
                self.json_value(&mut a[i], depth + 1);
            }
            Value::Object(o) if descend && !o.is_empty() => {
                let keys: Vec<String> = o.keys().cloned().collect();
                let k = &keys[self.below(keys.len())];
                let child = o.get_mut(k).unwrap();
                self.json_value(child, depth + 1);
            }
            Value::Array(a) => match self.below(5) {
                0 => a.clear(),
                1 if !a.is_empty() => {
                    let i = self.below(a.len());
                    a.remove(i);
                }
                2 if !a.is_empty() => {
                    let i = self.below(a.len());
                    let x = a[i].clone();
                    for _ in 0..1 + self.below(40) {
                        a.push(x.clone());
                    }
                }
                _ => *v = self.json_scalar(),
            },
            Value::Object(o) => match self.below(4) {
                0 if !o.is_empty() => {
                    let keys: Vec<String> = o.keys().cloned().collect();
                    let k = keys[self.below(keys.len())].clone();
                    o.remove(&k);
                }
                1 => {
                    o.insert("extra".into(), self.json_scalar());
                }
                _ => *v = self.json_scalar(),
            },
            Value::String(s) if self.chance(2) => {
                // Strings may hold JSON themselves (safetensors metadata): mutate inside.
                let inner = self.json_text(&s.clone());
                *s = String::from_utf8_lossy(&inner).into_owned();
            }
            _ => *v = self.json_scalar(),
        }
    }

    fn json_scalar(&mut self) -> serde_json::Value {
        use serde_json::{json, Value};
        match self.below(12) {
            0 => json!(0),
            1 => json!(-1),
            2 => json!(u64::MAX),
            3 => json!(i64::MIN),
            4 => json!(1e300),
            5 => json!(-1e300),
            6 => json!(f32::MAX as f64 * 2.0),
            7 => json!(u32::MAX),
            8 => Value::Null,
            9 => json!("x"),
            10 => json!([]),
            _ => json!(self.rng.next_u64() % 100_000),
        }
    }

    /// Structural mutation of a safetensors file: its JSON header (shapes, dtypes,
    /// offsets, names, metadata incl. the model config), its length prefix, or its
    /// data (NaN / inf written over values); else byte-level mutations.
    pub fn safetensors(&mut self, file: &[u8]) -> Vec<u8> {
        let parsed = split_safetensors(file);
        let Some((header, data)) = parsed else {
            return self.bytes(file);
        };
        match self.below(8) {
            0 => return self.bytes(file),
            1 => {
                // Non-finite or huge values in the data.
                let mut v = file.to_vec();
                let start = file.len() - data.len();
                for _ in 0..1 + self.below(8) {
                    if data.len() < 4 {
                        break;
                    }
                    let i = start + self.below(data.len() - 3);
                    let w: [u8; 4] = match self.below(6) {
                        0 => 0x7E00u16.to_le_bytes().repeat(2).try_into().unwrap(), // f16 NaN
                        1 => 0x7C00u16.to_le_bytes().repeat(2).try_into().unwrap(), // f16 inf
                        2 => 0x7BFFu16.to_le_bytes().repeat(2).try_into().unwrap(), // f16 max
                        3 => self.pick(&WORDS).to_le_bytes(),
                        _ => {
                            // A plausible value (f32, or two f16 halves).
                            let x = (self.rng.next_f64() * 4.0 - 2.0) as f32;
                            if self.chance(2) {
                                x.to_le_bytes()
                            } else {
                                let h = half_bits(x).to_le_bytes();
                                [h[0], h[1], h[0], h[1]]
                            }
                        }
                    };
                    v[i..i + 4].copy_from_slice(&w);
                }
                return v;
            }
            _ => {}
        }
        let mut h: serde_json::Value = match serde_json::from_slice(header) {
            Ok(h) => h,
            Err(_) => return self.bytes(file),
        };
        let names: Vec<String> = h
            .as_object()
            .map(|o| o.keys().cloned().collect())
            .unwrap_or_default();
        if names.is_empty() {
            return self.bytes(file);
        }
        for _ in 0..1 + self.below(3) {
            let name = names[self.below(names.len())].clone();
            let obj = h.as_object_mut().unwrap();
            if name == "__metadata__" {
                if let Some(m) = obj.get_mut(&name) {
                    self.json_value(m, 0);
                }
                continue;
            }
            let Some(entry) = obj.get_mut(&name) else {
                continue;
            };
            match self.below(7) {
                0 => {
                    // Shape: a dimension changed, added or removed.
                    if let Some(s) = entry.get_mut("shape").and_then(|s| s.as_array_mut()) {
                        match self.below(4) {
                            0 if !s.is_empty() => {
                                let i = self.below(s.len());
                                s[i] = serde_json::json!(self.pick(&[
                                    0u64,
                                    1,
                                    2,
                                    3,
                                    u32::MAX as u64,
                                    u64::MAX,
                                    1 << 31,
                                    1 << 62
                                ]));
                            }
                            1 => s.push(serde_json::json!(self.pick(&[1u64, 2, u64::MAX]))),
                            2 => {
                                s.pop();
                            }
                            _ => s.reverse(),
                        }
                    }
                }
                1 => {
                    let d = self.pick(&[
                        "F16", "F32", "BF16", "F64", "U8", "I8", "I32", "U32", "I64", "U64",
                        "BOOL", "F8_E4M3", "XYZ",
                    ]);
                    if let Some(o) = entry.as_object_mut() {
                        o.insert("dtype".into(), serde_json::json!(d));
                    }
                }
                2 => {
                    if let Some(o) = entry.get_mut("data_offsets").and_then(|s| s.as_array_mut()) {
                        if o.len() == 2 {
                            let a = o[0].as_u64().unwrap_or(0);
                            let b = o[1].as_u64().unwrap_or(0);
                            let (a, b) = match self.below(5) {
                                0 => (b, a),
                                1 => (a, b.wrapping_add(self.below(9) as u64)),
                                2 => (a.wrapping_sub(self.below(9) as u64), b),
                                3 => (a, u64::MAX),
                                _ => (a, data.len() as u64 + 1 + self.below(64) as u64),
                            };
                            o[0] = serde_json::json!(a);
                            o[1] = serde_json::json!(b);
                        }
                    }
                }
                3 => {
                    obj.remove(&name);
                }
                4 => {
                    // Renamed (the reader must report the missing tensor).
                    let e = obj.remove(&name).unwrap();
                    obj.insert(format!("{name}x"), e);
                }
                _ => self.json_value(entry, 1),
            }
        }
        let new_header = serde_json::to_vec(&h).unwrap();
        let mut out = Vec::with_capacity(8 + new_header.len() + data.len());
        let len = match self.below(10) {
            0 => self.pick(&QUADS),
            1 => new_header.len() as u64 + 1,
            _ => new_header.len() as u64,
        };
        out.extend_from_slice(&len.to_le_bytes());
        out.extend_from_slice(&new_header);
        out.extend_from_slice(data);
        out
    }

    /// PNG mutation that keeps chunk CRCs valid (so the decoder goes past the CRC
    /// check): IHDR fields (width, height, depth, colour type, interlace) changed,
    /// chunk lengths changed, IDAT bytes changed; else byte-level mutations.
    pub fn png(&mut self, file: &[u8]) -> Vec<u8> {
        if self.chance(3) || file.len() < 33 {
            return self.bytes(file);
        }
        let mut v = file.to_vec();
        // IHDR data at 16..29, CRC at 29..33.
        match self.below(6) {
            0 => {
                let w = self.pick(&[0u32, 1, 7, 16385, 1 << 16, u32::MAX, 0x7FFF_FFFF, 8192]);
                v[16..20].copy_from_slice(&w.to_be_bytes());
            }
            1 => {
                let w = self.pick(&[0u32, 1, 7, 16385, 1 << 16, u32::MAX, 0x7FFF_FFFF, 8192]);
                v[20..24].copy_from_slice(&w.to_be_bytes());
            }
            2 => v[24] = self.pick(&[1u8, 2, 4, 8, 16, 3, 0, 255]),
            3 => v[25] = self.pick(&[0u8, 2, 3, 4, 6, 1, 7, 255]),
            4 => v[28] = self.pick(&[0u8, 1, 2]),
            _ => {
                // Mutate inside a random chunk's data, then fix that chunk's CRC.
                let chunks = png_chunks(&v);
                if let Some(&(start, len)) = chunks.get(self.below(chunks.len())) {
                    if len > 0 {
                        let i = start + 8 + self.below(len);
                        v[i] = self.rng.next_u64() as u8;
                    }
                }
            }
        }
        fix_png_crcs(&mut v);
        v
    }
}

/// f16 bits of a value in [-2, 2] (enough precision for mutations).
fn half_bits(x: f32) -> u16 {
    let b = x.to_bits();
    let sign = ((b >> 16) & 0x8000) as u16;
    let exp = ((b >> 23) & 0xFF) as i32 - 127 + 15;
    if exp <= 0 {
        return sign;
    }
    sign | ((exp as u16) << 10) | ((b >> 13) & 0x3FF) as u16
}

fn find_digit(s: &[u8], from: usize) -> Option<usize> {
    (from..s.len())
        .chain(0..from)
        .find(|&i| s[i].is_ascii_digit() && (i == 0 || !s[i - 1].is_ascii_digit()))
}

/// (header JSON, data) of a well-formed safetensors file.
pub fn split_safetensors(file: &[u8]) -> Option<(&[u8], &[u8])> {
    let n = u64::from_le_bytes(file.get(..8)?.try_into().ok()?) as usize;
    let header = file.get(8..8usize.checked_add(n)?)?;
    Some((header, &file[8 + n..]))
}

/// (offset, data length) of every chunk of a PNG.
fn png_chunks(v: &[u8]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut at = 8;
    while at + 12 <= v.len() {
        let len = u32::from_be_bytes(v[at..at + 4].try_into().unwrap()) as usize;
        if at + 12 + len > v.len() {
            break;
        }
        out.push((at, len));
        at += 12 + len;
    }
    out
}

fn fix_png_crcs(v: &mut [u8]) {
    for (at, len) in png_chunks(v) {
        let crc = crc32(&v[at + 4..at + 8 + len]);
        v[at + 8 + len..at + 12 + len].copy_from_slice(&crc.to_be_bytes());
    }
}

fn crc32(data: &[u8]) -> u32 {
    let mut c = 0xFFFF_FFFFu32;
    for &b in data {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xEDB8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    !c
}

/// What one case did: the reader's typed error (or `Ok`), and the input to save when
/// it is the first of its error class.
pub struct Outcome {
    pub result: Result<(), String>,
    pub input: Vec<u8>,
}

/// Per-target numbers of a run.
pub struct Report {
    pub target: &'static str,
    pub executions: u64,
    pub ok: u64,
    pub err: u64,
    pub classes: BTreeMap<String, u64>,
    pub seconds: f64,
}

/// An error message with numbers and paths masked, as a cheap coverage proxy.
pub fn error_class(msg: &str) -> String {
    let mut out = String::new();
    let mut last_hash = false;
    for ch in msg.chars() {
        if ch.is_ascii_digit() {
            if !last_hash {
                out.push('#');
            }
            last_hash = true;
        } else {
            out.push(ch);
            last_hash = false;
        }
        if out.len() > 160 {
            break;
        }
    }
    out.replace(&std::env::temp_dir().display().to_string(), "$TMP")
}

pub fn env_seconds() -> Option<f64> {
    std::env::var("HDVPD_FUZZ_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
}

fn base_seed() -> u64 {
    std::env::var("HDVPD_FUZZ_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0x5eed)
}

/// Longest time one case may take before the target fails as a hang.
pub const CASE_TIMEOUT: Duration = Duration::from_secs(30);

/// Runs `case` for `default_cases` cases (or `HDVPD_FUZZ_SECONDS`) on a worker
/// thread; every case under `catch_unwind`; a case that panics or runs past
/// [`CASE_TIMEOUT`] fails the test, naming the target, case and seed, after saving
/// its input. `make` builds the per-target state on the worker thread.
pub fn run<S, M, C>(target: &'static str, default_cases: u64, make: M, case: C) -> Report
where
    M: FnOnce() -> S + Send + 'static,
    C: Fn(&mut S, &mut Mutator) -> Outcome + Send + 'static,
{
    let seconds = env_seconds();
    let seed = base_seed() ^ hash(target);
    let save = std::env::var("HDVPD_FUZZ_SAVE")
        .ok()
        .map(|d| std::path::PathBuf::from(d).join(target));
    let (tx, rx) = mpsc::channel::<Result<Option<Result<(), String>>, String>>();
    let start = Instant::now();
    let worker = std::thread::Builder::new()
        .name(format!("fuzz-{target}"))
        .stack_size(64 << 20)
        .spawn(move || {
            let mut state = make();
            let mut m = Mutator::new(seed);
            // HDVPD_FUZZ_CASE=i replays case i alone (its state built fresh).
            let only: Option<u64> = std::env::var("HDVPD_FUZZ_CASE")
                .ok()
                .and_then(|s| s.parse().ok());
            let mut i = only.unwrap_or(0);
            let default_cases = only.map_or(default_cases, |i| i + 1);
            let deadline = seconds.map(|s| Instant::now() + Duration::from_secs_f64(s));
            let mut seen = std::collections::HashSet::new();
            loop {
                let done = match deadline {
                    Some(d) => Instant::now() >= d,
                    None => i >= default_cases,
                };
                if done {
                    let _ = tx.send(Ok(None));
                    return;
                }
                // Each case's mutator is seeded from (seed, i): a case replays alone.
                m.rng = SplitMix64::new(seed ^ i.wrapping_mul(0x9e37_79b9_7f4a_7c15));
                let r = catch_unwind(AssertUnwindSafe(|| case(&mut state, &mut m)));
                match r {
                    Ok(o) => {
                        if let (Some(dir), Err(e)) = (&save, &o.result) {
                            if seen.insert(error_class(e)) {
                                let _ = std::fs::create_dir_all(dir);
                                let _ = std::fs::write(dir.join(format!("case-{i}.bin")), &o.input);
                            }
                        }
                        if tx.send(Ok(Some(o.result))).is_err() {
                            return;
                        }
                    }
                    Err(p) => {
                        let msg = p
                            .downcast_ref::<String>()
                            .cloned()
                            .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                            .unwrap_or_default();
                        let _ = tx.send(Err(format!(
                            "{target}: case {i} (seed {seed:#x}) panicked: {msg}"
                        )));
                        return;
                    }
                }
                i += 1;
            }
        })
        .unwrap();
    let mut report = Report {
        target,
        executions: 0,
        ok: 0,
        err: 0,
        classes: BTreeMap::new(),
        seconds: 0.0,
    };
    loop {
        match rx.recv_timeout(CASE_TIMEOUT) {
            Ok(Ok(None)) => break,
            Ok(Ok(Some(r))) => {
                report.executions += 1;
                match r {
                    Ok(()) => report.ok += 1,
                    Err(e) => {
                        report.err += 1;
                        *report.classes.entry(error_class(&e)).or_default() += 1;
                    }
                }
            }
            Ok(Err(panic)) => panic!("{panic}"),
            Err(mpsc::RecvTimeoutError::Timeout) => panic!(
                "{target}: case {} (seed {seed:#x}) ran past {CASE_TIMEOUT:?} (hang)",
                report.executions
            ),
            Err(mpsc::RecvTimeoutError::Disconnected) => {
                panic!("{target}: worker died after {} cases", report.executions)
            }
        }
    }
    worker.join().unwrap();
    report.seconds = start.elapsed().as_secs_f64();
    print_report(&report);
    report
}

pub fn print_report(r: &Report) {
    eprintln!(
        "fuzz {}: {} executions in {:.1} s ({:.0}/s), {} Ok, {} Err, {} distinct errors",
        r.target,
        r.executions,
        r.seconds,
        r.executions as f64 / r.seconds.max(1e-9),
        r.ok,
        r.err,
        r.classes.len()
    );
    if env_seconds().is_some() {
        for (c, n) in &r.classes {
            eprintln!("  {n:>8}  {c}");
        }
    }
}

fn hash(s: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in s.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// A fresh scratch directory for one target.
pub fn scratch_dir(target: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("hdvpd-fuzz-{target}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Replays every file of `dir` (the committed regression corpus) whose name starts
/// with `prefix` through `check`, each under `catch_unwind` and a watchdog that ends
/// the test binary with a failure if one runs past [`CASE_TIMEOUT`].
pub fn replay_corpus(dir: &std::path::Path, prefix: &str, mut check: impl FnMut(&[u8])) -> usize {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .map(|r| r.filter_map(|e| e.ok()).map(|e| e.path()).collect())
        .unwrap_or_default();
    entries.sort();
    entries.retain(|p| {
        p.file_name()
            .is_some_and(|n| n.to_string_lossy().starts_with(prefix))
    });
    let (tx, rx) = mpsc::channel::<Option<std::path::PathBuf>>();
    let watchdog = std::thread::spawn(move || {
        let mut current = None;
        loop {
            match rx.recv_timeout(CASE_TIMEOUT) {
                Ok(Some(p)) => current = Some(p),
                Ok(None) | Err(mpsc::RecvTimeoutError::Disconnected) => return,
                Err(mpsc::RecvTimeoutError::Timeout) => {
                    // Straight to stderr: the test harness's capture would lose it.
                    use std::io::Write;
                    let _ = writeln!(
                        std::io::stderr(),
                        "corpus input {current:?} ran past {CASE_TIMEOUT:?} (hang)"
                    );
                    std::process::exit(101);
                }
            }
        }
    });
    for p in &entries {
        tx.send(Some(p.clone())).unwrap();
        let bytes = std::fs::read(p).unwrap();
        let r = catch_unwind(AssertUnwindSafe(|| check(&bytes)));
        assert!(r.is_ok(), "corpus input {} panicked", p.display());
    }
    tx.send(None).unwrap();
    watchdog.join().unwrap();
    entries.len()
}
