/* APE Tuner report pages: draw the figures of the embedded report data, and while anything can
 * still change (flags.live), poll the REST API every 2 s and apply the new data without a
 * reload; pages with flags.poll (the campaign list) keep polling every 10 s when idle.
 *
 * The data (see service/report.py) carries every shown value pre-formatted in `display`;
 * elements say what they show:
 *   data-bind="key"            textContent = display[key]
 *   data-width="key"           style.width = display[key] (progress bars)
 *   data-class="key"           className = data-class-prefix + display[key]
 *   data-show-if="flag"        hidden unless flags[flag]
 *   data-figure="name"         Plotly figure figures[name]
 *   data-validate="url"        a button that POSTs {executions: data-executions} to url
 * window.apeReport tells tests when the figures are drawn (ready, readyAt = performance.now();
 * plotlyAt: when plotly.js was there to draw with).
 */
(function () {
  "use strict";
  var POLL_MS = 2000;
  var IDLE_POLL_MS = 10000;  // pages with flags.poll but nothing running (the campaign list)
  var CONFIG = { displaylogo: false, responsive: true };
  var node = document.getElementById("report-data");
  var state = {
    ready: false, readyAt: null, startAt: performance.now(), plotlyAt: null, polls: 0,
    errors: 0, data: null, polling: false
  };
  window.apeReport = state;
  if (!node) { state.ready = true; return; }
  state.data = JSON.parse(node.textContent);

  function each(selector, fn) {
    Array.prototype.forEach.call(document.querySelectorAll(selector), fn);
  }

  function apply(d) {
    var display = d.display || {}, flags = d.flags || {}, figures = d.figures || {};
    each("[data-bind]", function (el) {
      var v = display[el.getAttribute("data-bind")];
      if (v !== undefined && el.textContent !== v) { el.textContent = v === null ? "\u2014" : v; }
    });
    each("[data-width]", function (el) {
      var v = display[el.getAttribute("data-width")];
      if (v !== undefined) { el.style.width = v; }
    });
    each("[data-class]", function (el) {
      var v = display[el.getAttribute("data-class")];
      if (v !== undefined) { el.className = (el.getAttribute("data-class-prefix") || "") + v; }
    });
    each("[data-show-if]", function (el) {
      el.hidden = !flags[el.getAttribute("data-show-if")];
    });
    if (!document.querySelector("[data-figure]")) { return Promise.resolve([]); }
    return plotlyReady().then(function (ok) {
      if (state.plotlyAt === null) { state.plotlyAt = performance.now(); }
      var draws = [];
      if (!ok) { return draws; }
      each("[data-figure]", function (el) {
        var fig = figures[el.getAttribute("data-figure")];
        // A hidden div has no size; it is drawn when its section shows.
        if (!fig || el.closest("[hidden]")) { return; }
        draws.push(Plotly.react(el, fig.data, fig.layout, CONFIG));
      });
      return Promise.all(draws);
    });
  }

  // plotly.js loads asynchronously from the head (or is inlined above, in a report file).
  function plotlyReady() {
    if (typeof Plotly !== "undefined") { return Promise.resolve(true); }
    var tag = document.getElementById("plotly-js");
    if (!tag) { return Promise.resolve(false); }
    return new Promise(function (resolve) {
      tag.addEventListener("load", function () { resolve(typeof Plotly !== "undefined"); });
      tag.addEventListener("error", function () { resolve(false); });
    });
  }

  function schedule() {
    var d = state.data;
    var flags = d.flags || {};
    if (state.polling || !(flags.live || flags.poll) || !d.urls || !d.urls.api) { return; }
    state.polling = true;
    setTimeout(poll, flags.live ? POLL_MS : IDLE_POLL_MS);
  }

  // The campaign list binds existing rows only: when campaigns appear or go, reload it.
  function rowsChanged(d) {
    return d.kind === "index" && state.data.display && d.display &&
      d.display.ids !== state.data.display.ids;
  }

  function poll() {
    fetch(state.data.urls.api, { cache: "no-store", headers: { Accept: "application/json" } })
      .then(function (r) { if (!r.ok) { throw new Error("HTTP " + r.status); } return r.json(); })
      .then(function (d) {
        if (rowsChanged(d)) { window.location.reload(); return; }
        state.data = d; state.polls += 1; return apply(d);
      })
      .catch(function () { state.errors += 1; })  // server restarting: try again next time
      .then(function () { state.polling = false; schedule(); });
  }

  function validate(button) {
    var message = button.parentNode.querySelector("[data-validate-message]");
    button.disabled = true;
    fetch(button.getAttribute("data-validate"), {
      method: "POST",
      headers: { "Content-Type": "application/json", Accept: "application/json" },
      body: JSON.stringify({ executions: parseInt(button.getAttribute("data-executions"), 10) })
    }).then(function (r) {
      return r.json().then(function (body) { return { ok: r.ok, status: r.status, body: body }; });
    }).then(function (res) {
      if (res.ok) {
        if (message) { message.textContent = "validation started"; }
        state.data.flags.live = true;
        schedule();
      } else {
        var detail = res.body && res.body.detail;
        if (typeof detail !== "string") { detail = JSON.stringify(detail); }
        if (message) { message.textContent = "refused (" + res.status + "): " + detail; }
        button.disabled = false;
      }
    }).catch(function (err) {
      if (message) { message.textContent = "failed: " + err; }
      button.disabled = false;
    });
  }

  each("[data-validate]", function (el) {
    el.addEventListener("click", function () { validate(el); });
  });

  apply(state.data).then(function () {
    state.ready = true;
    state.readyAt = performance.now();
    schedule();
  }, function (err) {
    state.ready = true;
    state.readyAt = performance.now();
    throw err;
  });
})();
