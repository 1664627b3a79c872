// Builds the meeting page's static assets into web/dist/ with esbuild (make web): one ES module
// bundle, nothing fetched at run time. zenoh-ts ships wasm-bindgen modules that import their
// .wasm as an ES module (the "bundler" target), which esbuild does not do: the plugin below
// turns each such import into a module that embeds the bytes and instantiates them at load
// (top-level await), with the imports the .wasm names.
import { build } from "esbuild";
import { copyFileSync, mkdirSync, readFileSync } from "node:fs";
import { basename, dirname, resolve } from "node:path";
import { fileURLToPath } from "node:url";

const here = dirname(fileURLToPath(import.meta.url));

const wasmModules = {
  name: "wasm-esm",
  setup(b) {
    b.onResolve({ filter: /\.wasm$/ }, (args) => ({ path: resolve(args.resolveDir, args.path), namespace: "wasm-esm" }));
    b.onLoad({ filter: /.*/, namespace: "wasm-esm" }, (args) => {
      const module = new WebAssembly.Module(readFileSync(args.path));
      const importsFrom = [...new Set(WebAssembly.Module.imports(module).map((i) => i.module))];
      const lines = [`import bytes from ${JSON.stringify(args.path + "?bytes")};`];
      importsFrom.forEach((m, i) => lines.push(`import * as imports${i} from ${JSON.stringify(resolve(dirname(args.path), m))};`));
      const table = importsFrom.map((m, i) => `${JSON.stringify(m)}: imports${i}`).join(", ");
      lines.push(`const { instance } = await WebAssembly.instantiate(bytes, { ${table} });`);
      for (const e of WebAssembly.Module.exports(module)) lines.push(`export const ${e.name} = instance.exports.${e.name};`);
      return { contents: lines.join("\n"), resolveDir: dirname(args.path), loader: "js" };
    });
    b.onResolve({ filter: /\.wasm\?bytes$/ }, (args) => ({ path: args.path.replace(/\?bytes$/, ""), namespace: "wasm-bytes" }));
    b.onLoad({ filter: /.*/, namespace: "wasm-bytes" }, (args) => ({ contents: readFileSync(args.path), loader: "binary" }));
  },
};

export async function buildPage({ entry = resolve(here, "src/page/main.js"), outdir = resolve(here, "dist") } = {}) {
  mkdirSync(outdir, { recursive: true });
  await build({
    entryPoints: [entry],
    bundle: true,
    format: "esm",
    target: "es2022",
    outfile: resolve(outdir, basename(entry)),
    plugins: [wasmModules],
    logLevel: "warning",
    minify: false,
    sourcemap: false,
  });
  return outdir;
}

if (process.argv[1] === fileURLToPath(import.meta.url)) {
  const [entry, outdir] = process.argv.slice(2);
  const out = await buildPage(entry ? { entry: resolve(entry), outdir: resolve(outdir) } : {});
  if (!entry) copyFileSync(resolve(here, "src/page/index.html"), resolve(out, "index.html"));
  console.log(`facecodec: page built into ${out}`);
}
