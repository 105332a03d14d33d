//! A chunk source behind the link: requests and chunks cross `seam-link-protocol` through a
//! simulated network.
