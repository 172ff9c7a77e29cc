//! What the page has to tell its user that no other part of it shows — a refused request, an
//! abort waiting for the server's answer, a video frame that does not decode — each a notice of
//! its own with its own dismiss. A notice from the same source replaces that source's earlier one
//! (a repeat of the same text is counted, not stacked), so a failing source cannot bury the
//! others, and dismissing one never clears another.

/// Where a notice comes from: one notice per source at a time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Source {
    /// A REST request the page sent (create, stop, acknowledge) and its refusal.
    Request,
    /// The control socket's answers (an approval refused, not connected).
    Control,
    /// An abort on its way and the server's answer.
    Abort,
    /// The stream socket could not be opened.
    Stream,
    /// A stereo frame that could not be decoded.
    Frames,
    /// What the server's rig allows.
    Rig,
}

impl Source {
    /// The `data-source` of its element (tests and style read it).
    pub fn code(self) -> &'static str {
        match self {
            Source::Request => "request",
            Source::Control => "control",
            Source::Abort => "abort",
            Source::Stream => "stream",
            Source::Frames => "frames",
            Source::Rig => "rig",
        }
    }
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Notice {
    /// Unique for the page's life: a dismiss names the notice it saw, not a later one.
    pub id: u64,
    pub source: Source,
    pub text: String,
    /// How many times this text came in a row (1: once).
    pub repeats: u32,
}

impl Notice {
    /// What is shown: the text, and how often it came when more than once.
    pub fn shown(&self) -> String {
        if self.repeats > 1 {
            format!("{} (×{})", self.text, self.repeats)
        } else {
            self.text.clone()
        }
    }
}

/// The page's notices, oldest first.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Notices {
    next_id: u64,
    items: Vec<Notice>,
}

impl Notices {
    /// Shows `text` from `source`: replaces that source's notice (a new id: a dismiss of the old
    /// text does not clear the new one), or counts a repeat of the same text.
    pub fn show(&mut self, source: Source, text: impl Into<String>) {
        let text = text.into();
        if let Some(notice) = self.items.iter_mut().find(|n| n.source == source) {
            if notice.text == text {
                notice.repeats = notice.repeats.saturating_add(1);
            } else {
                self.next_id += 1;
                *notice = Notice {
                    id: self.next_id,
                    source,
                    text,
                    repeats: 1,
                };
            }
            return;
        }
        self.next_id += 1;
        self.items.push(Notice {
            id: self.next_id,
            source,
            text,
            repeats: 1,
        });
    }

    /// Shows the error of `result`, or clears the source's notice when it succeeded (what it
    /// complained about has been done).
    pub fn show_result<T>(&mut self, source: Source, result: &Result<T, String>) {
        match result {
            Ok(_) => self.clear(source),
            Err(error) => self.show(source, error.clone()),
        }
    }

    /// The condition behind `source`'s notice is over.
    pub fn clear(&mut self, source: Source) {
        self.items.retain(|n| n.source != source);
    }

    /// The user dismissed notice `id`: that one only. False when it is gone already.
    pub fn dismiss(&mut self, id: u64) -> bool {
        let before = self.items.len();
        self.items.retain(|n| n.id != id);
        self.items.len() != before
    }

    pub fn items(&self) -> &[Notice] {
        &self.items
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_dismiss_clears_only_its_own_notice_and_a_source_keeps_one_notice() {
        let mut notices = Notices::default();
        notices.show(Source::Request, "the last roll-out faulted");
        notices.show(Source::Abort, "abort sent; waiting for the server");
        assert_eq!(notices.items().len(), 2);
        // The abort's answer replaces its own notice, not the request's.
        notices.show(Source::Abort, "abort not confirmed: nothing is live");
        assert_eq!(notices.items().len(), 2);
        let request = notices.items()[0].clone();
        assert_eq!(request.source, Source::Request);
        assert!(notices.dismiss(request.id));
        assert!(!notices.dismiss(request.id), "gone already");
        assert_eq!(notices.items().len(), 1);
        assert_eq!(
            notices.items()[0].text,
            "abort not confirmed: nothing is live"
        );
    }

    #[test]
    fn a_repeat_is_counted_and_a_new_text_gets_a_new_id() {
        let mut notices = Notices::default();
        notices.show(Source::Frames, "a frame did not decode");
        let first = notices.items()[0].id;
        notices.show(Source::Frames, "a frame did not decode");
        assert_eq!(notices.items().len(), 1);
        assert_eq!(notices.items()[0].shown(), "a frame did not decode (×2)");
        assert_eq!(notices.items()[0].id, first);
        // A dismiss sent for the old text must not clear a different one that replaced it.
        notices.show(Source::Frames, "a frame is not a stereo pair");
        assert!(!notices.dismiss(first));
        assert_eq!(notices.items()[0].shown(), "a frame is not a stereo pair");
    }

    #[test]
    fn a_success_clears_its_sources_notice_only() {
        let mut notices = Notices::default();
        notices.show_result::<()>(Source::Request, &Err("refused".into()));
        notices.show(Source::Control, "not connected for control: cannot approve");
        notices.show_result(Source::Request, &Ok(()));
        assert_eq!(notices.items().len(), 1);
        assert_eq!(notices.items()[0].source, Source::Control);
    }
}
