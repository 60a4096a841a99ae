import { defineConfig } from "vite";

// The Python package serves the built page; `npm run dev` proxies the API to a running studio.
export default defineConfig({
  base: "./",
  build: { outDir: "../../src/crowdface/studio/static", emptyOutDir: true, chunkSizeWarningLimit: 1200 },
  server: { proxy: { "/api": "http://127.0.0.1:8765" } },
});
