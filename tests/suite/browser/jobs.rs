//! The jobs page: statuses, a running job's progress per chain, the keyboard focus through
//! its redraws, cancel, why a finished job has no retry, a failed refresh reported until one works, and paging by cursor.

use std::time::Duration;

use serde_json::json;

use super::certify_example;
use super::webdriver::{Browser, Driver, missing_browser};
use crate::support::server::{SLOW, Server, get_json, http, temp_dir, wait_job};

/// The jobs page lists every job with its status, shows a running job's progress with the
/// stage of every chain the API reports, keeps the keyboard focus on a job's button through
/// its 2 s redraws, and its cancel button cancels a running job, which then offers a retry
/// until its upload is deleted, and says so after; a failed refresh is reported until a
/// refresh works again.
pub(super) fn jobs_page(b: &Browser<'_>, url: &str) {
    let slow = certify_example(url, SLOW, false, &[]);
    let running = wait_job(url, &slow, Duration::from_secs(60), |j| {
        j["status"] == "running"
            && j["progress"]["chains"]
                .as_object()
                .is_some_and(|c| c.len() > 1)
    });
    let reported: Vec<String> = running["progress"]["chains"]
        .as_object()
        .unwrap()
        .keys()
        .cloned()
        .collect();
    assert_eq!(b.open(&format!("{url}/ui/")), "ready");
    // Chains only join the board, so the page, polled later, shows at least these: the lead
    // chain in the first line, every other one with its `stage/stages` in the second.
    let shown = b.wait_for(
        "the running job's progress with every chain",
        &format!(
            "const p = document.querySelector('tr[data-job-id=\"{slow}\"] .progress'); \
             if (!p) return null; \
             const lead = p.querySelector('small').textContent.split(' · ').slice(3); \
             const others = p.dataset.chains ? p.dataset.chains.split(' ') : []; \
             const want = {reported}; \
             if (!want.every(c => others.includes(c) || lead.includes(c))) return null; \
             return [others, p.querySelector('.chains').textContent]",
            reported = json!(reported)
        ),
    );
    let line = shown[1].as_str().unwrap();
    for name in shown[0].as_array().unwrap() {
        let name = name.as_str().unwrap();
        let at = line
            .find(&format!("{name} "))
            .unwrap_or_else(|| panic!("{name} not in {line:?}"));
        let (stage, stages) = line[at + name.len() + 1..]
            .split(' ')
            .next()
            .and_then(|s| s.split_once('/'))
            .unwrap_or_else(|| panic!("no stage/stages after {name} in {line:?}"));
        let (stage, stages): (u32, u32) = (stage.parse().unwrap(), stages.parse().unwrap());
        assert!((1..=stages).contains(&stage), "{name}: {stage}/{stages}");
    }
    b.screenshot("jobs-running", 1280);
    // The redraw replaces the table: the focus moves to the new row's same button.
    b.js(
        &format!(
            "window.oldJobs = document.getElementById('jobs'); \
             document.querySelector('tr[data-job-id=\"{slow}\"] button[data-action=cancel]').focus()"
        ),
        json!([]),
    );
    let focus = b.wait_for(
        "a redraw of the jobs",
        "if (document.getElementById('jobs') === window.oldJobs) return null; \
         const e = document.activeElement, r = e.closest('tr'); \
         return [r ? r.dataset.jobId : e.tagName, e.dataset.action || null]",
    );
    assert_eq!(focus, json!([slow, "cancel"]), "the focus after a redraw");
    b.click(&format!(
        "tr[data-job-id=\"{slow}\"] button[data-action=cancel]"
    ));
    wait_job(url, &slow, Duration::from_secs(60), |j| {
        j["status"] == "cancelled"
    });
    let all = get_json(url, "/jobs?limit=100", 200);
    let want: Vec<(String, String)> = all["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|j| {
            (
                j["id"].as_str().unwrap().into(),
                j["status"].as_str().unwrap().into(),
            )
        })
        .collect();
    let shown = b.wait_for(
        "the jobs list to show the cancel",
        &format!(
            "const r = [...document.querySelectorAll('#jobs tbody tr')].map(r => [r.dataset.jobId, r.dataset.status]); \
             return r.some(x => x[0] === '{slow}' && x[1] === 'cancelled') ? r : null"
        ),
    );
    assert_eq!(shown, json!(want));
    // A finished job offers a retry while its upload is kept, and says why not once deleted.
    let retry = |b: &Browser<'_>| {
        b.js(
            &format!(
                "const r = document.querySelector('tr[data-job-id=\"{slow}\"]'); \
                 return [!!r.querySelector('button[data-action=retry]'), r.innerText.includes('upload deleted: no retry')]"
            ),
            json!([]),
        )
    };
    assert_eq!(retry(b), json!([true, false]));
    let deleted = http(url, "DELETE", &format!("/jobs/{slow}"), &[], b"");
    assert_eq!(
        deleted.status,
        200,
        "{}",
        String::from_utf8_lossy(&deleted.body)
    );
    b.wait_for(
        "the row to say its upload is deleted",
        &format!(
            "const r = document.querySelector('tr[data-job-id=\"{slow}\"]'); \
             return r && !r.querySelector('button[data-action=retry]') && r.innerText.includes('upload deleted: no retry')"
        ),
    );
    // The API out of reach (fetch rejects, as when the server is down), then back.
    b.js(
        "window.realFetch = window.fetch; \
         window.fetch = () => Promise.reject(new TypeError('Failed to fetch'))",
        json!([]),
    );
    let said = b.wait_for(
        "the failed refresh",
        "const n = document.querySelector('p.notice'); \
         return !n.hidden && n.textContent.startsWith('Refresh failed') && n.textContent",
    );
    assert!(
        said.as_str()
            .unwrap()
            .contains("the server cannot be reached"),
        "{said}"
    );
    b.js("window.fetch = window.realFetch", json!([]));
    b.wait_for(
        "the notice to go once a refresh works",
        "return document.querySelector('p.notice').hidden",
    );
    b.assert_clean_console("jobs");
    b.screenshot("jobs", 1280);
    b.screenshot("jobs-narrow", 420);
}

/// The jobs listing pages through the API's cursor: 101 jobs show as the newest 100 with an
/// "older →" link, whose page holds the oldest job and a link back to the newest. Without
/// certificates, the policies page says where a policy_id comes from: the upload's metadata.
#[test]
fn the_jobs_listing_pages_through_the_cursor() {
    if let Some(why) = missing_browser() {
        eprintln!("{why}");
        return;
    }
    let dir = temp_dir("browser-pages");
    let srv = Server::start(&dir, &["--workers", "0"]);
    let url = srv.url.clone();
    let ids: Vec<String> = (0..101)
        .map(|i| crate::support::server::submit(&url, crate::support::server::TINY, i))
        .collect();
    let driver = Driver::start();
    let profile = temp_dir("browser-pages-profile");
    let b = driver.session(&profile);
    let page = |b: &Browser<'_>| {
        b.js(
            "return [[...document.querySelectorAll('#jobs tbody tr')].length, \
               [...document.querySelectorAll('nav.pager a')].map(a => [a.textContent, a.getAttribute('href')])]",
            json!([]),
        )
    };
    assert_eq!(b.open(&format!("{url}/ui/jobs")), "ready");
    let first = page(&b);
    assert_eq!(first[0], 100, "{first}");
    let links = first[1].as_array().unwrap();
    assert_eq!(links.len(), 1, "{first}");
    assert_eq!(links[0][0], "older →");
    let older = links[0][1].as_str().unwrap().to_string();
    assert!(older.starts_with("/ui/jobs?cursor="), "{older}");
    assert_eq!(b.open(&format!("{url}{older}")), "ready");
    let second = page(&b);
    assert_eq!(second, json!([1, [["← newest", "/ui/jobs"]]]), "{second}");
    let shown = b.js(
        "return document.querySelector('#jobs tbody tr').dataset.jobId",
        json!([]),
    );
    assert_eq!(shown, json!(ids[0]), "the older page is not the oldest job");
    b.assert_clean_console("jobs, an older page");
    // POST /jobs takes no `?policy_id=`: the empty state does not suggest one.
    assert_eq!(b.open(&format!("{url}/ui/policies")), "empty");
    let said = b.main_text();
    assert!(
        said.contains("metadata") && !said.contains("?policy_id"),
        "{said}"
    );
    b.assert_clean_console("policies, none yet");
    let _ = std::fs::remove_dir_all(&profile);
}
