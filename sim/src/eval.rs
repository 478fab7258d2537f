//! `coloc-sim eval`: coloc's filters on real recordings (filled in below).
