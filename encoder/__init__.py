"""Analysis: enrolment corpora, the demo speaker, appearance descriptors and trackers."""
