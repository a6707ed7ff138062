// Live job page: listens to the job's Server-Sent Events and swaps the live sections in place;
// the browser never polls. When the job finishes, the details below are fetched once.
(function () {
  "use strict";
  const live = document.getElementById("live");
  if (!live || !window.EventSource) return;
  document.body.dataset.updates = "0";
  if (live.dataset.terminal === "true") return;
  const source = new EventSource(live.dataset.events + "?since=" + encodeURIComponent(live.dataset.digest || ""));
  source.addEventListener("update", function (event) {
    const data = JSON.parse(event.data);
    live.innerHTML = data.html;
    live.dataset.digest = data.digest;
    document.body.dataset.updates = String(Number(document.body.dataset.updates) + 1);
  });
  source.addEventListener("done", function () {
    source.close();
    live.dataset.terminal = "true";
    // One fetch of the finished page for the sections that only change at the end (funnel,
    // costs, media, buttons); the page itself is not reloaded.
    fetch(window.location.pathname, { credentials: "same-origin" })
      .then(function (r) { return r.text(); })
      .then(function (text) {
        const doc = new DOMParser().parseFromString(text, "text/html");
        for (const id of ["details", "live"]) {
          const fresh = doc.getElementById(id);
          const here = document.getElementById(id);
          if (fresh && here) here.innerHTML = fresh.innerHTML;
        }
        const actions = doc.querySelector(".actions");
        const mine = document.querySelector(".actions");
        if (actions && mine) mine.innerHTML = actions.innerHTML;
        document.body.dataset.finished = "true";
      });
  });
  source.addEventListener("gone", function () {
    source.close();
    window.location.assign("/ui");
  });
})();
