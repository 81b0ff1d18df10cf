//! Experiments over several seeds: the spread of every result.
//!
//! `bellows experiment … --seeds N` runs the same experiment on N simulated
//! joints (seeds S…S+N−1: each its own build errors and noise) and reports,
//! beside the first seed's usual fields, an `over_seeds` object that has, at
//! the same path as each numeric result that varies with the seed,
//! `{mean, sd, min, max}`. What does not vary (the configuration echoed
//! back, the paper's constants) is left out, and so are the paper's numbers
//! (`paper_*`) and test statistics (`paired_t`) whatever they do: a mean of
//! p-values means nothing.

use serde_json::{Map, Value, json};

/// Keys never averaged: the paper's constants and test statistics.
fn excluded(key: &str) -> bool {
    key.starts_with("paper_") || key == "paired_t"
}

/// mean, sample SD (0 for one value), min and max.
fn stats(xs: &[f64]) -> Value {
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let sd = if xs.len() > 1 { (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt() } else { 0.0 };
    let min = xs.iter().copied().fold(f64::INFINITY, f64::min);
    let max = xs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    json!({"mean": mean, "sd": sd, "min": min, "max": max})
}

/// The spread of `reports` (the same experiment at each seed), path by
/// path; `None` where nothing under this path varies.
fn spread(reports: &[&Value]) -> Option<Value> {
    let first = reports.first()?;
    match first {
        Value::Number(_) => {
            let xs: Vec<f64> = reports.iter().filter_map(|r| r.as_f64()).collect();
            // A field that is not a number at every seed (null at one) is not a result to average.
            if xs.len() != reports.len() || xs.iter().all(|x| *x == xs[0]) {
                return None;
            }
            Some(stats(&xs))
        }
        Value::Object(o) => {
            let mut out = Map::new();
            for k in o.keys().filter(|k| !excluded(k)) {
                let at: Vec<&Value> = reports.iter().filter_map(|r| r.get(k)).collect();
                if at.len() == reports.len()
                    && let Some(v) = spread(&at)
                {
                    out.insert(k.clone(), v);
                }
            }
            (!out.is_empty()).then_some(Value::Object(out))
        }
        Value::Array(a) => {
            // Element by element, where every seed has the same length; null where one does not vary.
            if reports.iter().any(|r| r.as_array().map(Vec::len) != Some(a.len())) {
                return None;
            }
            let items: Vec<Value> =
                (0..a.len()).map(|i| spread(&reports.iter().map(|r| &r[i]).collect::<Vec<_>>()).unwrap_or(Value::Null)).collect();
            items.iter().any(|v| !v.is_null()).then_some(Value::Array(items))
        }
        _ => None,
    }
}

/// `over_seeds` for `reports`, one per seed of `seeds`: `n`, `seeds`, and
/// the spread of every result that varies.
pub fn over_seeds(reports: &[Value], seeds: &[u64]) -> Value {
    let refs: Vec<&Value> = reports.iter().collect();
    let mut out = match spread(&refs) {
        Some(Value::Object(o)) => o,
        _ => Map::new(),
    };
    out.insert("n".into(), json!(reports.len()));
    out.insert("seeds".into(), json!(seeds));
    Value::Object(out)
}

/// Each varying result as a line, `path: mean ± sd [min, max]`, for the
/// text output.
pub fn summary_lines(over: &Value) -> Vec<String> {
    fn walk(v: &Value, path: &str, out: &mut Vec<String>) {
        match v {
            Value::Object(o) if o.contains_key("mean") && o.contains_key("sd") => {
                let f = |k: &str| o[k].as_f64().unwrap_or(f64::NAN);
                out.push(format!("{path}: {:.3} ± {:.3} [{:.3}, {:.3}]", f("mean"), f("sd"), f("min"), f("max")));
            }
            Value::Object(o) => {
                for (k, x) in o.iter().filter(|(k, _)| *k != "n" && *k != "seeds") {
                    walk(x, &if path.is_empty() { k.clone() } else { format!("{path}.{k}") }, out);
                }
            }
            Value::Array(a) => {
                for (i, x) in a.iter().enumerate() {
                    walk(x, &format!("{path}[{i}]"), out);
                }
            }
            _ => {}
        }
    }
    let mut out = Vec::new();
    walk(over, "", &mut out);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn varying_results_get_their_spread_at_the_same_path_and_constants_do_not() {
        let a = json!({"rmse_deg": {"one": 1.0, "two": 2.0}, "paper_rmse_deg": {"one": 1.2}, "fit_samples": 100, "force_n": 90.0,
                       "paired_t": {"t": 1.0, "p": 0.3}, "per_step": [1.0, 5.0], "feedback": "imu", "maybe": null});
        let b = json!({"rmse_deg": {"one": 3.0, "two": 2.0}, "paper_rmse_deg": {"one": 1.2}, "fit_samples": 100, "force_n": 90.0,
                       "paired_t": {"t": 3.0, "p": 0.01}, "per_step": [2.0, 5.0], "feedback": "imu", "maybe": 1.0});
        let c = json!({"rmse_deg": {"one": 2.0, "two": 2.0}, "paper_rmse_deg": {"one": 1.2}, "fit_samples": 100, "force_n": 90.0,
                       "paired_t": {"t": 2.0, "p": 0.1}, "per_step": [3.0, 5.0], "feedback": "imu", "maybe": 2.0});
        let o = over_seeds(&[a, b, c], &[7, 8, 9]);
        assert_eq!(o["n"], 3);
        assert_eq!(o["seeds"], json!([7, 8, 9]));
        assert_eq!(o["rmse_deg"]["one"], json!({"mean": 2.0, "sd": 1.0, "min": 1.0, "max": 3.0}));
        // Constant, the paper's, test statistics, text and a sometimes-null field: none averaged.
        assert!(o["rmse_deg"].get("two").is_none());
        for k in ["paper_rmse_deg", "fit_samples", "force_n", "paired_t", "feedback", "maybe"] {
            assert!(o.get(k).is_none(), "{k} should not be averaged: {o}");
        }
        assert_eq!(o["per_step"][0]["mean"], 2.0);
        assert!(o["per_step"][1].is_null());
        let lines = summary_lines(&o);
        assert_eq!(lines, vec!["per_step[0]: 2.000 ± 1.000 [1.000, 3.000]", "rmse_deg.one: 2.000 ± 1.000 [1.000, 3.000]"]);
    }

    #[test]
    fn one_seed_has_nothing_that_varies() {
        let o = over_seeds(&[json!({"x": 1.0})], &[3]);
        assert_eq!(o, json!({"n": 1, "seeds": [3]}));
    }
}
