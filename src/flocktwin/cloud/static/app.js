// flocktwin dashboard: acknowledging an alert through the API, with the session cookie
// and the CSRF header a cross-site form cannot send. Nothing else runs in the browser.
document.addEventListener("click", async (ev) => {
  const b = ev.target.closest("button[data-ack]");
  if (!b) return;
  b.disabled = true;
  const r = await fetch(`/api/v1/alerts/${b.dataset.ack}/ack`, {
    method: "POST",
    credentials: "same-origin",
    headers: {"X-Flocktwin-CSRF": "1", "Content-Type": "application/json"},
    body: JSON.stringify({note: "acknowledged on the dashboard"}),
  });
  if (r.ok) { location.reload(); return; }
  const err = document.getElementById("ack-error");
  let msg = `HTTP ${r.status}`;
  try { msg = (await r.json()).detail || msg; } catch (e) { /* not JSON */ }
  err.textContent = `could not acknowledge: ${msg}`;
  err.hidden = false;
  b.disabled = false;
});
