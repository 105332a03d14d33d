//! Offline inter-chunk error analysis (the study's Figures 4–5).
