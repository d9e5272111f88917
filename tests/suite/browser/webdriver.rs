//! A WebDriver client for the dashboard tests: a chromedriver process on a free loopback
//! port, a headless Chromium session over the W3C WebDriver HTTP protocol (with `ureq`),
//! page loads, scripts, the console log and screenshots.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{Value, json};

use crate::support::server::free_port;

const CHROMIUM: &str = "/usr/bin/chromium";
const CHROMEDRIVER: &str = "/usr/bin/chromedriver";
/// The key WebDriver names an element reference by (W3C WebDriver §12.1).
const ELEMENT: &str = "element-6066-11e4-a52e-4f735466cecf";

/// Why the browser tests cannot run here, if they cannot.
pub(super) fn missing_browser() -> Option<String> {
    [CHROMIUM, CHROMEDRIVER]
        .iter()
        .find(|p| !Path::new(p).exists())
        .map(|p| format!("skipped: {p} is missing (.ci/run installs chromium and chromium-driver with apt-get)"))
}

/// A chromedriver process on a free loopback port.
pub(super) struct Driver {
    child: Child,
    url: String,
    agent: ureq::Agent,
}

impl Drop for Driver {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Driver {
    pub(super) fn start() -> Driver {
        let port = free_port();
        let child = Command::new(CHROMEDRIVER)
            .arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("start chromedriver");
        let agent = ureq::Agent::config_builder()
            .http_status_as_error(false)
            .timeout_global(Some(Duration::from_secs(60)))
            .build()
            .new_agent();
        let d = Driver {
            child,
            url: format!("http://127.0.0.1:{port}"),
            agent,
        };
        let until = Instant::now() + Duration::from_secs(20);
        while d.call("GET", "/status", None).is_err() {
            assert!(Instant::now() < until, "chromedriver did not start");
            std::thread::sleep(Duration::from_millis(100));
        }
        d
    }

    /// One WebDriver command: its `value`, or the error's message.
    pub(super) fn call(
        &self,
        method: &str,
        path: &str,
        body: Option<Value>,
    ) -> Result<Value, String> {
        let url = format!("{}{path}", self.url);
        let resp = match (method, body) {
            ("GET", _) => self.agent.get(&url).call(),
            ("DELETE", _) => self.agent.delete(&url).call(),
            (_, b) => self
                .agent
                .post(&url)
                .header("Content-Type", "application/json")
                .send(b.unwrap_or(json!({})).to_string()),
        }
        .map_err(|e| format!("{method} {path}: {e}"))?;
        let ok = resp.status().is_success();
        let text = resp
            .into_body()
            .read_to_string()
            .map_err(|e| e.to_string())?;
        let v: Value = serde_json::from_str(&text).map_err(|e| format!("{e}: {text}"))?;
        if ok {
            Ok(v["value"].clone())
        } else {
            Err(format!("{method} {path}: {}", v["value"]))
        }
    }

    /// A fresh headless Chromium (its own temporary profile) logging the console, saving
    /// downloads under `<profile>/downloads` without asking.
    pub(super) fn session(&self, profile: &Path) -> Browser<'_> {
        let downloads = profile.join("downloads");
        let caps = json!({"capabilities": {"alwaysMatch": {
            "browserName": "chrome",
            "goog:loggingPrefs": {"browser": "ALL"},
            "goog:chromeOptions": {
                "binary": CHROMIUM,
                "args": ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                    "--no-first-run", "--disable-background-networking",
                    "--disable-component-update", "--disable-sync",
                    format!("--user-data-dir={}", profile.display()),
                    "--window-size=1280,800"],
                "prefs": {
                    "download.default_directory": downloads.display().to_string(),
                    "download.prompt_for_download": false,
                },
            },
        }}});
        let v = self
            .call("POST", "/session", Some(caps))
            .expect("a Chromium session");
        Browser {
            driver: self,
            id: v["sessionId"].as_str().unwrap().to_string(),
            downloads,
        }
    }
}

/// One browser session.
pub(super) struct Browser<'a> {
    driver: &'a Driver,
    id: String,
    downloads: PathBuf,
}

impl Drop for Browser<'_> {
    fn drop(&mut self) {
        let _ = self
            .driver
            .call("DELETE", &format!("/session/{}", self.id), None);
    }
}

impl Browser<'_> {
    pub(super) fn cmd(&self, method: &str, path: &str, body: Option<Value>) -> Value {
        let p = format!("/session/{}{path}", self.id);
        self.driver.call(method, &p, body).unwrap()
    }

    pub(super) fn go(&self, url: &str) {
        self.cmd("POST", "/url", Some(json!({"url": url})));
    }

    /// Run `script` (a function body; `arguments` are `args`) in the page; its return value.
    pub(super) fn js(&self, script: &str, args: Value) -> Value {
        self.cmd(
            "POST",
            "/execute/sync",
            Some(json!({"script": script, "args": args})),
        )
    }

    /// The text the page's `#main` shows.
    pub(super) fn main_text(&self) -> String {
        let v = self.js(
            "return document.getElementById('main').innerText",
            json!([]),
        );
        v.as_str().unwrap_or_default().to_string()
    }

    /// Poll `script` until it returns something truthy (not null/false/""), or panic.
    pub(super) fn wait_for(&self, what: &str, script: &str) -> Value {
        let until = Instant::now() + Duration::from_secs(30);
        loop {
            let v = self.js(script, json!([]));
            let truthy = !(v.is_null() || v == json!(false) || v == json!(""));
            if truthy {
                return v;
            }
            assert!(
                Instant::now() < until,
                "waited 30 s for {what}; the page says: {}",
                self.main_text()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// The bytes of the download saved as `name`, once it is complete (Chromium writes it as
    /// `name.crdownload` and renames it when done); panics after 30 s.
    pub(super) fn downloaded(&self, name: &str) -> Vec<u8> {
        let path = self.downloads.join(name);
        let until = Instant::now() + Duration::from_secs(30);
        while !path.exists() {
            assert!(
                Instant::now() < until,
                "waited 30 s for the download {name}"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
        std::fs::read(&path).unwrap()
    }

    /// Load `url` and wait until the page has rendered (main's state is not `loading`);
    /// that state.
    pub(super) fn open(&self, url: &str) -> String {
        self.go(url);
        let s = self.wait_for(
            &format!("{url} to render"),
            "const m = document.getElementById('main'); \
             return m && m.dataset.state !== 'loading' ? m.dataset.state : null",
        );
        s.as_str().unwrap().to_string()
    }

    /// The console entries since the last call (chromedriver's log endpoint).
    pub(super) fn console(&self) -> Vec<Value> {
        let body = Some(json!({"type": "browser"}));
        let p = format!("/session/{}/se/log", self.id);
        let v = self.driver.call("POST", &p, body.clone()).or_else(|_| {
            self.driver
                .call("POST", &format!("/session/{}/log", self.id), body)
        });
        v.expect("the browser log")
            .as_array()
            .cloned()
            .unwrap_or_default()
    }

    /// Panic with the entries if the console has errors or warnings (e.g. a CSP refusal).
    pub(super) fn assert_clean_console(&self, page: &str) {
        let bad: Vec<Value> = self
            .console()
            .into_iter()
            .filter(|e| e["level"] == "SEVERE" || e["level"] == "WARNING")
            .collect();
        assert!(bad.is_empty(), "{page}: console errors: {bad:#?}");
    }

    /// Click the element `css` selects. A page that refreshes (the jobs page redraws its
    /// rows every 2 s) may replace it between the find and the click: the click then finds
    /// it again, as a user's next click would reach the new row.
    pub(super) fn click(&self, css: &str) {
        for _ in 0..5 {
            let el = self.cmd(
                "POST",
                "/element",
                Some(json!({"using": "css selector", "value": css})),
            );
            let id = el[ELEMENT].as_str().unwrap().to_string();
            let p = format!("/session/{}/element/{id}/click", self.id);
            match self.driver.call("POST", &p, Some(json!({}))) {
                Ok(_) => return,
                Err(e) if e.contains("stale element reference") => continue,
                Err(e) => panic!("{e}"),
            }
        }
        panic!("{css}: the element went stale five times running");
    }

    pub(super) fn type_into(&self, css: &str, text: &str) {
        let el = self.cmd(
            "POST",
            "/element",
            Some(json!({"using": "css selector", "value": css})),
        );
        let id = el[ELEMENT].as_str().unwrap().to_string();
        self.cmd(
            "POST",
            &format!("/element/{id}/value"),
            Some(json!({"text": text})),
        );
    }

    /// A screenshot of the whole page at `width` px, under `<target>/ui-screenshots/`.
    pub(super) fn screenshot(&self, name: &str, width: u64) -> PathBuf {
        self.cmd(
            "POST",
            "/window/rect",
            Some(json!({"width": width, "height": 800})),
        );
        let h = self
            .js(
                "return Math.ceil(document.documentElement.scrollHeight)",
                json!([]),
            )
            .as_u64()
            .unwrap_or(800);
        self.cmd(
            "POST",
            "/window/rect",
            Some(json!({"width": width, "height": h.clamp(800, 6000) + 160})),
        );
        self.js("window.scrollTo(0, 0)", json!([]));
        std::thread::sleep(Duration::from_millis(300)); // charts follow the resize
        let png = base64_decode(self.cmd("GET", "/screenshot", None).as_str().unwrap());
        self.cmd(
            "POST",
            "/window/rect",
            Some(json!({"width": 1280, "height": 800})),
        );
        let dir = screenshot_dir();
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(format!("{name}.png"));
        std::fs::write(&path, png).unwrap();
        path
    }
}

/// `$CARGO_TARGET_DIR/ui-screenshots`, else `target/ui-screenshots` beside the test binary.
fn screenshot_dir() -> PathBuf {
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .or_else(|| {
            let exe = std::env::current_exe().ok()?;
            // target/<profile>/deps/suite-…
            exe.ancestors().nth(3).map(Path::to_path_buf)
        })
        .unwrap_or_else(|| PathBuf::from("target"));
    target.join("ui-screenshots")
}

/// Standard base64 (RFC 4648 §4), as WebDriver sends screenshots.
fn base64_decode(s: &str) -> Vec<u8> {
    let val = |c: u8| -> u32 {
        match c {
            b'A'..=b'Z' => u32::from(c - b'A'),
            b'a'..=b'z' => u32::from(c - b'a') + 26,
            b'0'..=b'9' => u32::from(c - b'0') + 52,
            b'+' => 62,
            b'/' => 63,
            _ => panic!("not base64: {c}"),
        }
    };
    let clean: Vec<u8> = s.bytes().filter(|c| !c.is_ascii_whitespace()).collect();
    let mut out = Vec::with_capacity(clean.len() / 4 * 3);
    for chunk in clean.chunks(4) {
        let data: Vec<u8> = chunk.iter().copied().filter(|&c| c != b'=').collect();
        let mut n = 0u32;
        for (i, &c) in data.iter().enumerate() {
            n |= val(c) << (18 - 6 * i);
        }
        for i in 0..data.len().saturating_sub(1) {
            out.push((n >> (16 - 8 * i)) as u8);
        }
    }
    out
}

/// The screenshot decoder is RFC 4648 base64 (§10 vectors).
#[test]
fn base64_decoder_vectors() {
    for (enc, dec) in [
        ("", ""),
        ("Zg==", "f"),
        ("Zm8=", "fo"),
        ("Zm9v", "foo"),
        ("Zm9vYg==", "foob"),
        ("Zm9vYmFy", "foobar"),
    ] {
        assert_eq!(base64_decode(enc), dec.as_bytes());
    }
}
