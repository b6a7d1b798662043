// Audio thread: mono float samples -> pcm16 chunks of `chunk` samples, with their peak and RMS
// for the level meter. Chunks are transferred, not copied.
class PcmCapture extends AudioWorkletProcessor {
  constructor(options) {
    super();
    this.chunk = options.processorOptions.chunk;
    this.buf = new Int16Array(this.chunk);
    this.n = 0;
    this.peak = 0;
    this.sumsq = 0;
  }

  process(inputs) {
    const ch = inputs[0] && inputs[0][0];
    if (!ch) return true;
    for (let i = 0; i < ch.length; i++) {
      const s = ch[i];
      const a = Math.abs(s);
      if (a > this.peak) this.peak = a;
      this.sumsq += s * s;
      // x * 32768 rounded undoes the browser's int16 -> float conversion exactly.
      let v = Math.round(s * 32768);
      this.buf[this.n++] = v > 32767 ? 32767 : (v < -32768 ? -32768 : v);
      if (this.n === this.chunk) {
        this.port.postMessage({pcm: this.buf.buffer, peak: this.peak, rms: Math.sqrt(this.sumsq / this.chunk)},
                              [this.buf.buffer]);
        this.buf = new Int16Array(this.chunk);
        this.n = 0;
        this.peak = 0;
        this.sumsq = 0;
      }
    }
    return true;
  }
}

registerProcessor("pcm-capture", PcmCapture);
