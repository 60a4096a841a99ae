// Downloads: what the studio makes arrives as files in the browser, named, with progress,
// and a failure says what went wrong instead of saving an error page as a file.

/** Fetch `url` and hand it to the browser as a download; returns its size in bytes. */
export async function download(url: string, fallbackName: string): Promise<number> {
  let res: Response;
  try {
    res = await fetch(url);
  } catch {
    throw new Error("the studio server did not answer: is it still running?");
  }
  if (!res.ok) {
    const body = await res.json().catch(() => ({ error: res.statusText }));
    throw new Error(body.error ?? res.statusText);
  }
  const blob = await res.blob();
  const named = /filename="?([^";]+)"?/.exec(res.headers.get("content-disposition") ?? "");
  save(URL.createObjectURL(blob), named ? named[1] : fallbackName);
  return blob.size;
}

/** Hand `href` (a blob URL) to the browser as a file named `name`, then free it. */
function save(href: string, name: string): void {
  const a = document.createElement("a");
  a.href = href;
  a.download = name;
  document.body.append(a);
  a.click();
  a.remove();
  // The browser has taken the file once the click is handled; a minute is ample before freeing it.
  setTimeout(() => URL.revokeObjectURL(href), 60_000);
}

/** "3/24 …" in a progress message: how far a job is, for a progress bar. */
export function fraction(message: string | undefined): number | null {
  const m = /(\d+)\/(\d+)/.exec(message ?? "");
  return m && Number(m[2]) > 0 ? Number(m[1]) / Number(m[2]) : null;
}
