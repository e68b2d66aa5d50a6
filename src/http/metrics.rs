//! Prometheus metrics, hand-rolled: a request counter and a latency histogram per method,
//! matched route template and status, plus the CPU workers gauge.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::Mutex;
use std::time::Duration;

/// Upper bounds of the latency histogram's buckets, seconds.
pub const BUCKETS: [f64; 14] = [
    0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0,
];

#[derive(Debug, Default, Clone)]
struct Series {
    count: u64,
    sum_secs: f64,
    buckets: [u64; BUCKETS.len()],
}

/// The request metrics of this process.
#[derive(Debug, Default)]
pub struct Metrics {
    series: Mutex<BTreeMap<(String, String, u16), Series>>,
}

impl Metrics {
    /// Counts one request. `route` is the matched template (e.g. `/v1/projects/{project}`), or
    /// `unmatched`, so that paths never blow up the label set.
    pub fn record(&self, method: &str, route: &str, status: u16, elapsed: Duration) {
        let secs = elapsed.as_secs_f64();
        let mut series = self.series.lock().unwrap_or_else(|e| e.into_inner());
        let s = series
            .entry((method.to_owned(), route.to_owned(), status))
            .or_default();
        s.count += 1;
        s.sum_secs += secs;
        for (bucket, le) in s.buckets.iter_mut().zip(BUCKETS) {
            if secs <= le {
                *bucket += 1;
            }
        }
    }

    /// The Prometheus text exposition (format 0.0.4).
    pub fn render(&self, cpu_workers: usize, cpu_busy: usize) -> String {
        let series = self
            .series
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone();
        let mut out = String::new();
        out.push_str("# HELP bimloc_http_requests_total HTTP requests answered.\n");
        out.push_str("# TYPE bimloc_http_requests_total counter\n");
        for ((method, route, status), s) in &series {
            let _ = writeln!(
                out,
                "bimloc_http_requests_total{{method=\"{method}\",route=\"{}\",status=\"{status}\"}} {}",
                escape(route),
                s.count
            );
        }
        out.push_str("# HELP bimloc_http_request_duration_seconds Time to answer HTTP requests.\n");
        out.push_str("# TYPE bimloc_http_request_duration_seconds histogram\n");
        for ((method, route, status), s) in &series {
            let labels = format!(
                "method=\"{method}\",route=\"{}\",status=\"{status}\"",
                escape(route)
            );
            for (n, le) in s.buckets.iter().zip(BUCKETS) {
                let _ = writeln!(
                    out,
                    "bimloc_http_request_duration_seconds_bucket{{{labels},le=\"{le}\"}} {n}"
                );
            }
            let _ = writeln!(
                out,
                "bimloc_http_request_duration_seconds_bucket{{{labels},le=\"+Inf\"}} {}",
                s.count
            );
            let _ = writeln!(
                out,
                "bimloc_http_request_duration_seconds_sum{{{labels}}} {}",
                s.sum_secs
            );
            let _ = writeln!(
                out,
                "bimloc_http_request_duration_seconds_count{{{labels}}} {}",
                s.count
            );
        }
        out.push_str("# HELP bimloc_cpu_workers CPU workers for imports and localize.\n");
        out.push_str("# TYPE bimloc_cpu_workers gauge\n");
        let _ = writeln!(out, "bimloc_cpu_workers {cpu_workers}");
        out.push_str("# HELP bimloc_cpu_workers_busy CPU workers busy now.\n");
        out.push_str("# TYPE bimloc_cpu_workers_busy gauge\n");
        let _ = writeln!(out, "bimloc_cpu_workers_busy {cpu_busy}");
        out
    }
}

fn escape(label: &str) -> String {
    label
        .replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_is_cumulative() {
        let m = Metrics::default();
        m.record("GET", "/healthz", 200, Duration::from_millis(3));
        m.record("GET", "/healthz", 200, Duration::from_millis(300));
        let text = m.render(2, 0);
        assert!(text.contains(
            r#"bimloc_http_requests_total{method="GET",route="/healthz",status="200"} 2"#
        ));
        assert!(text.contains(r#"route="/healthz",status="200",le="0.005"} 1"#));
        assert!(text.contains(r#"route="/healthz",status="200",le="0.5"} 2"#));
        assert!(text.contains(r#"route="/healthz",status="200",le="+Inf"} 2"#));
    }
}
