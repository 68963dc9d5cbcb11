// The glare frame's unclipped relit codes are kept in a 16-bit normalised target as
// min(code, RELIT_RANGE) / RELIT_RANGE: steps of 0.004 code, and a code of 256 or more
// stays white after any glare is added (glare ≥ 0), so the clip loses nothing. Half the
// bytes of a float target, which every pixel of a glare frame writes.
#define RELIT_RANGE 256.0
