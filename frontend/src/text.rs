//! Counted words as people read them: "1 frame", "2 frames", "0 episodes".

/// `n` and the noun in the number it takes: `one` for exactly one, `many` otherwise.
pub fn count(n: u64, one: &str, many: &str) -> String {
    format!("{n} {}", if n == 1 { one } else { many })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_is_singular_and_everything_else_plural() {
        assert_eq!(count(1, "episode", "episodes"), "1 episode");
        assert_eq!(count(0, "episode", "episodes"), "0 episodes");
        assert_eq!(count(2, "frame", "frames"), "2 frames");
        assert_eq!(count(71, "frame", "frames"), "71 frames");
    }
}
