//! The console shell's words, in one place (its message catalogue): the header's (page links,
//! who is signed in, the connection's title, the server's version), the sign-in form's and the
//! protocol warning. The live page's words are in `live/words.rs`, the review page's in
//! `review_words.rs`. Builds on every target, so its tests run natively.

pub const CONSOLE: &str = "Console";
pub const SUPERVISE: &str = "Supervise";
pub const REVIEW: &str = "Review";
pub const SIGN_OUT: &str = "sign out";
pub const SERVER: &str = "server ";
pub const WAITING_FOR_SERVER: &str = "waiting for the server";
pub const ACCESS_TOKEN: &str = "Access token";
pub const TOKEN_PLACEHOLDER: &str = "smt_… (surgmoe users add prints it)";
pub const SIGN_IN: &str = "Sign in";

/// Who is signed in, as the header shows it.
pub fn signed_in(user: &str, role: &str) -> String {
    format!("{user} · {role}").to_lowercase()
}

/// The connection indicator's title while connected.
pub fn up_for(uptime_s: f64) -> String {
    format!("up {uptime_s:.0} s")
}

/// A health request unanswered for `waited_s`: the connection counts as lost.
pub fn no_answer(waited_s: f64) -> String {
    format!("no answer from the server for {waited_s:.0} s")
}

pub fn protocol_mismatch(server: u32) -> String {
    format!(
        "server speaks protocol v{server}, this console v{}: reload the page",
        surgmoe_shared::PROTOCOL_VERSION
    )
}

/// An outage while checking a stored token: the token is kept and checked again.
pub fn cannot_check_sign_in(reason: &str) -> String {
    format!("cannot check the sign-in ({reason}); trying again")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(target_arch = "wasm32")]
    use wasm_bindgen_test::wasm_bindgen_test as test;

    #[test]
    fn the_header_names_the_user_and_role_in_lower_case_and_the_warning_both_protocols() {
        assert_eq!(signed_in("Olivia", "Operator"), "olivia · operator");
        let warning = protocol_mismatch(2);
        assert!(
            warning.contains("v2") && warning.contains("reload"),
            "{warning}"
        );
        assert_eq!(no_answer(5.2), "no answer from the server for 5 s");
    }
}
