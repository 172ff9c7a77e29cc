// The review page's Web Worker: PhaseNet (surgmoe-review-worker, wasm32) over an episode's
// frames, off the page's thread. Messages in: {type: "load", config, weights} (ArrayBuffers),
// {type: "run", first, frames: [{left, right}]} (JPEG ArrayBuffers). Messages out: "loaded",
// "result" per frame {index, probs}, "done" {frames, ms} (inference time only), "error" {message}.
// Errors are answered as messages, never thrown.
import init, { PhaseNetRunner } from "/pkg/worker/surgmoe_review_worker.js";

let runner = null;
let canvas = null;

async function rgba(jpeg) {
  const bitmap = await createImageBitmap(new Blob([jpeg], { type: "image/jpeg" }));
  if (!canvas || canvas.width !== bitmap.width || canvas.height !== bitmap.height) {
    canvas = new OffscreenCanvas(bitmap.width, bitmap.height);
  }
  const ctx = canvas.getContext("2d", { willReadFrequently: true });
  ctx.drawImage(bitmap, 0, 0);
  const { data } = ctx.getImageData(0, 0, bitmap.width, bitmap.height);
  bitmap.close();
  return { data: new Uint8Array(data.buffer), width: canvas.width, height: canvas.height };
}

self.onmessage = async (event) => {
  const message = event.data;
  try {
    if (message.type === "load") {
      await init();
      runner = new PhaseNetRunner(new Uint8Array(message.config), new Uint8Array(message.weights));
      self.postMessage({ type: "loaded" });
    } else if (message.type === "run") {
      if (!runner) throw new Error("PhaseNet is not loaded");
      let ms = 0;
      for (let i = 0; i < message.frames.length; i++) {
        const left = await rgba(message.frames[i].left);
        const right = await rgba(message.frames[i].right);
        const started = performance.now();
        const probs = runner.predict_rgba(left.data, right.data, left.width, left.height);
        ms += performance.now() - started;
        self.postMessage({ type: "result", index: message.first + i, probs: Array.from(probs) });
      }
      self.postMessage({ type: "done", frames: message.frames.length, ms });
    }
  } catch (error) {
    self.postMessage({ type: "error", message: String(error && error.message ? error.message : error) });
  }
};
