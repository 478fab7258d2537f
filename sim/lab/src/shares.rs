//! Work cut into contiguous shares, one thread per share: the in-process agents' steps and the
//! bound's per-user updates, on the threads a seed's run leaves idle.

/// Runs `f` on `items` cut into at most `threads` contiguous shares, each on a thread of its own
/// (none spawned for a single share), and returns each share's result, in order. A panic in `f`
/// is passed on.
pub(crate) fn in_shares<T: Send, R: Send>(mut items: Vec<T>, threads: usize, f: impl Fn(Vec<T>) -> R + Sync) -> Vec<R> {
    let share = items.len().div_ceil(threads.max(1)).max(1);
    if share >= items.len() {
        return vec![f(items)];
    }
    let mut shares = Vec::new();
    while items.len() > share {
        let rest = items.split_off(share);
        shares.push(std::mem::replace(&mut items, rest));
    }
    shares.push(items);
    let f = &f;
    std::thread::scope(|s| {
        let handles: Vec<_> = shares.into_iter().map(|share| s.spawn(move || f(share))).collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
            .collect()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shares_keep_the_order_and_every_item() {
        for threads in [0, 1, 2, 3, 7, 20] {
            let sums = in_shares((0..10).collect(), threads, |share: Vec<u32>| share);
            assert!(sums.len() <= threads.max(1), "{threads}: {sums:?}");
            assert_eq!(sums.concat(), (0..10).collect::<Vec<_>>(), "{threads}");
        }
        assert_eq!(in_shares(Vec::<u32>::new(), 2, |s| s.len()), vec![0]);
    }
}
