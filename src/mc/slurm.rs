//! Shards of a batch: `--shard K/N` or Slurm's job-array variables.

use crate::error::{Error, Result};

/// The shard K/N from `--shard K/N`, else from Slurm's job-array variables
/// (`SLURM_ARRAY_TASK_ID` − `SLURM_ARRAY_TASK_MIN`, `SLURM_ARRAY_TASK_COUNT`), else none.
pub fn shard_from(arg: Option<&str>) -> Result<Option<(usize, usize)>> {
    let bad = |why: String| Error::BadOption {
        option: "--shard".into(),
        why,
    };
    let parsed = match arg {
        Some(s) => {
            let (k, n) = s
                .split_once('/')
                .ok_or_else(|| bad(format!("expected K/N, got `{s}`")))?;
            let k: usize = k
                .trim()
                .parse()
                .map_err(|_| bad(format!("K in `{s}` is not a number")))?;
            let n: usize = n
                .trim()
                .parse()
                .map_err(|_| bad(format!("N in `{s}` is not a number")))?;
            Some((k, n))
        }
        None => match (
            std::env::var("SLURM_ARRAY_TASK_ID"),
            std::env::var("SLURM_ARRAY_TASK_COUNT"),
        ) {
            (Ok(id), Ok(count)) => {
                // A variable Slurm did not set has its default; one it set must be a number.
                let number = |name: &str, default: usize| -> Result<usize> {
                    match std::env::var(name) {
                        Ok(v) => v
                            .trim()
                            .parse()
                            .map_err(|_| bad(format!("{name} `{v}` is not a number"))),
                        Err(_) => Ok(default),
                    }
                };
                let min = number("SLURM_ARRAY_TASK_MIN", 0)?;
                let step = number("SLURM_ARRAY_TASK_STEP", 1)?;
                if step == 0 {
                    return Err(bad(
                        "SLURM_ARRAY_TASK_STEP 0 is invalid: an array's step is at least 1".into(),
                    ));
                }
                let id: usize = id
                    .trim()
                    .parse()
                    .map_err(|_| bad(format!("SLURM_ARRAY_TASK_ID `{id}` is not a number")))?;
                let count: usize = count.trim().parse().map_err(|_| {
                    bad(format!("SLURM_ARRAY_TASK_COUNT `{count}` is not a number"))
                })?;
                // `--array=MIN-MAX:STEP` numbers its COUNT tasks MIN, MIN + STEP, …: task K is
                // (ID − MIN)/STEP.
                let offset = id.checked_sub(min).ok_or_else(|| {
                    bad(format!(
                        "SLURM_ARRAY_TASK_ID {id} is below SLURM_ARRAY_TASK_MIN {min}"
                    ))
                })?;
                if step == 0 || offset % step != 0 {
                    return Err(bad(format!(
                        "SLURM_ARRAY_TASK_ID {id} is not MIN + K·STEP with MIN {min}, STEP {step} \
                         (an array with a list of ids is not supported: use --shard K/N)"
                    )));
                }
                Some((offset / step, count))
            }
            _ => None,
        },
    };
    if let Some((k, n)) = parsed
        && (n == 0 || k >= n)
    {
        return Err(bad(format!("need 0 ≤ K < N, got {k}/{n}")));
    }
    Ok(parsed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shard_parsing() {
        assert_eq!(shard_from(Some("1/4")).unwrap(), Some((1, 4)));
        assert!(shard_from(Some("4/4")).is_err());
        assert!(shard_from(Some("x")).is_err());
    }
}
