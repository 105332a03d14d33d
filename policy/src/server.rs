//! The policy side of the link: decodes inference requests, answers with chunks, keeps the clock in sync.
