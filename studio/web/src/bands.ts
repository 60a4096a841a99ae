// A measurement's band against its norm, as the member list, the rows and the overview colour
// it: beyond 3 SD, beyond 2 SD, or within (the server counts beyond_2sd and beyond_3sd alike).
export type Band = "z3" | "z2" | "z1";
export const zBand = (z: number): Band => (Math.abs(z) > 3 ? "z3" : Math.abs(z) > 2 ? "z2" : "z1");
