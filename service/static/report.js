/* APE Tuner report pages: draw the figures of the embedded report data, and while anything can
 * still change (flags.live), poll the REST API every 2 s and apply the new data without a
 * reload; pages with flags.poll (the campaign list) keep polling every 10 s when idle. A page
 * polls its own data only (urls.api: the campaign list, the page of campaigns it shows), and
 * not at all while its tab is hidden (document.visibilityState): it polls once at once when
 * shown again, then as before.
 *
 * The data (see service/report.py) carries every shown value pre-formatted in `display`;
 * elements say what they show:
 *   data-bind="key"            textContent = display[key]
 *   data-width="key"           style.width = display[key] (progress bars)
 *   data-class="key"           className = data-class-prefix + display[key]
 *   data-show-if="flag"        hidden unless flags[flag]
 *   data-figure="name"         Plotly figure figures[name]
 *   data-validate="url"        a button that POSTs {executions: data-executions} to url
 *   data-action="url"          a button that POSTs {} to url (cancel)
 *   data-create-campaign       the form of POST /api/campaigns
 *   data-token                 the API token, kept in sessionStorage for the tab's session;
 *                              every request of the page sends it (Authorization: Bearer),
 *                              and with data.auth.token the token fields show from the start
 *   data-download              a link (or, on a form, its GET) fetched with the token and
 *                              saved as a file, when a token is set; a plain link otherwise
 * window.apeReport tells tests when the figures are drawn (ready, readyAt = performance.now();
 * plotlyAt: when plotly.js was there to draw with), how many polls ran and whether polling
 * waits for the tab to be shown (paused).
 */
(function () {
  "use strict";
  var POLL_MS = 2000;
  var IDLE_POLL_MS = 10000;  // pages with flags.poll but nothing running (the campaign list)
  var CONFIG = { displaylogo: false, responsive: true };
  var node = document.getElementById("report-data");
  var state = {
    ready: false, readyAt: null, startAt: performance.now(), plotlyAt: null, polls: 0,
    errors: 0, data: null, polling: false, paused: false
  };
  window.apeReport = state;
  if (!node) { state.ready = true; return; }
  state.data = JSON.parse(node.textContent);

  function each(selector, fn) {
    Array.prototype.forEach.call(document.querySelectorAll(selector), fn);
  }

  function apply(d) {
    var display = d.display || {}, flags = d.flags || {};
    var figures = Object.assign({}, state.lazyFigures || {}, d.figures || {});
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
    renderTrials();
    if (!document.querySelector("[data-figure]")) { return Promise.resolve([]); }
    return plotlyReady().then(function (ok) {
      if (state.plotlyAt === null) { state.plotlyAt = performance.now(); }
      var draws = [];
      if (!ok) { return draws; }
      each("[data-figure]", function (el) {
        var fig = figures[el.getAttribute("data-figure")];
        // A hidden div has no size; it is drawn when its section shows.
        if (!fig || el.closest("[hidden]") || el.closest("details:not([open])")) { return; }
        draws.push(Plotly.react(el, fig.data, fig.layout, CONFIG).then(function () {
          onClickOpenTrial(el);
        }));
      });
      return Promise.all(draws);
    });
  }

  // -- the trials table: sorted, filtered and paged here, from data.trials_table -------------
  var PAGE_ROWS = 50;
  var trials = { sort: 1, dir: 1, filter: "", status: "", page: 0 };

  // Like Python's "%.4g" (service.report.fmt), so table cells read as the rest of the page.
  function fmtNum(v) {
    if (v === null || v === undefined || (typeof v === "number" && !isFinite(v))) {
      return "\u2014";
    }
    if (typeof v !== "number") { return String(v); }
    if (Number.isInteger(v)) { return String(v); }
    var a = Math.abs(v);
    if (a !== 0 && (a < 1e-4 || a >= 1e4)) {
      var e = v.toExponential(3).split("e");
      var exp = parseInt(e[1], 10);
      return String(parseFloat(e[0])) + "e" + (exp < 0 ? "-" : "+") +
        (Math.abs(exp) < 10 ? "0" : "") + Math.abs(exp);
    }
    return String(parseFloat(v.toPrecision(4)));
  }

  // "ape < 0.002" -> {key index, op, value}; anything else is text to find in the row.
  function parseFilter(text, columns) {
    var conds = [], words = [];
    text.split(",").forEach(function (part) {
      part = part.trim();
      if (!part) { return; }
      var m = part.match(/^([A-Za-z_][\w.]*)\s*(<=|>=|<|>|==|=|!=)\s*(-?[\d.]+(?:e-?\d+)?)$/i);
      if (m) {
        var name = m[1].toLowerCase(), idx = -1;
        columns.forEach(function (c, i) {
          var key = c.key.toLowerCase();
          if (key === name || key === "param." + name) { idx = i; }
        });
        if (idx >= 0) { conds.push({ i: idx, op: m[2], v: parseFloat(m[3]) }); return; }
      }
      words.push(part.toLowerCase());
    });
    return { conds: conds, words: words };
  }

  function keep(row, f, statusIdx, status) {
    if (status && row[statusIdx] !== status) { return false; }
    for (var k = 0; k < f.conds.length; k++) {
      var c = f.conds[k], x = row[c.i];
      if (typeof x !== "number") { return false; }
      var ok = c.op === "<" ? x < c.v : c.op === ">" ? x > c.v : c.op === "<=" ? x <= c.v :
        c.op === ">=" ? x >= c.v : c.op === "!=" ? x !== c.v : x === c.v;
      if (!ok) { return false; }
    }
    if (f.words.length) {
      var text = row.map(fmtNum).join(" ").toLowerCase();
      for (var w = 0; w < f.words.length; w++) {
        if (text.indexOf(f.words[w]) < 0) { return false; }
      }
    }
    return true;
  }

  function renderTrials() {
    var table = document.querySelector("[data-trials]");
    var t = state.data.trials_table;
    if (!table || !t) { return; }
    var cols = t.columns, statusIdx = 2;
    var f = parseFilter(trials.filter, cols);
    var rows = t.rows.filter(function (r) { return keep(r, f, statusIdx, trials.status); });
    var s = trials.sort, dir = trials.dir;
    rows.sort(function (a, b) {
      var x = a[s], y = b[s];
      if (x === y) { return a[1] - b[1]; }
      if (x === null || x === undefined) { return 1; }  // missing values last, either way
      if (y === null || y === undefined) { return -1; }
      return (x < y ? -1 : 1) * dir;
    });
    var pages = Math.max(1, Math.ceil(rows.length / PAGE_ROWS));
    trials.page = Math.min(trials.page, pages - 1);
    var start = trials.page * PAGE_ROWS;
    var base = state.data.urls && state.data.urls.trials;
    var head = "<thead><tr>" + cols.slice(1).map(function (c, j) {
      var i = j + 1, cls = (c.num ? "num" : "") + (i === s ? (dir > 0 ? " sorted-asc" :
        " sorted-desc") : "");
      return '<th class="' + cls + '" data-col="' + i + '">' + esc(c.label) + "</th>";
    }).join("") + "</tr></thead>";
    var body = rows.slice(start, start + PAGE_ROWS).map(function (r) {
      return '<tr data-trial="' + r[0] + '"' + (r[statusIdx] === "dropped" ? ' class="dropped"' : "") +
        ">" + r.slice(1).map(function (v, j) {
          var c = cols[j + 1], text = esc(fmtNum(v));
          if (c.key === "executions") { text += " / " + t.executions_per_trial; }
          if (c.key === "seq" && base) {
            text = '<a href="' + base + "/" + r[0] + '">' + text + "</a>";
          }
          return "<td" + (c.num ? ' class="num"' : "") + ">" + text + "</td>";
        }).join("") + "</tr>";
    }).join("");
    table.innerHTML = head + "<tbody>" + body + "</tbody>";
    setText("[data-trials-count]", rows.length + " of " + t.rows.length + " trials");
    setText("[data-trials-page]", "page " + (trials.page + 1) + " / " + pages);
    each("[data-trials-prev]", function (b) { b.disabled = trials.page === 0; });
    each("[data-trials-next]", function (b) { b.disabled = trials.page >= pages - 1; });
  }

  function esc(text) {
    return String(text).replace(/&/g, "&amp;").replace(/</g, "&lt;").replace(/>/g, "&gt;")
      .replace(/"/g, "&quot;");
  }

  function setText(selector, text) { each(selector, function (el) { el.textContent = text; }); }

  function wireTrials() {
    var table = document.querySelector("[data-trials]");
    if (!table) { return; }
    table.addEventListener("click", function (ev) {
      var th = ev.target.closest("th[data-col]");
      if (!th) { return; }
      var i = parseInt(th.getAttribute("data-col"), 10);
      trials.dir = trials.sort === i ? -trials.dir : 1;
      trials.sort = i;
      trials.page = 0;
      renderTrials();
    });
    each("[data-trials-filter]", function (el) {
      el.addEventListener("input", function () {
        trials.filter = el.value; trials.page = 0; renderTrials();
      });
    });
    each("[data-trials-status]", function (el) {
      el.addEventListener("change", function () {
        trials.status = el.value; trials.page = 0; renderTrials();
      });
    });
    each("[data-trials-prev]", function (el) {
      el.addEventListener("click", function () { trials.page -= 1; renderTrials(); });
    });
    each("[data-trials-next]", function (el) {
      el.addEventListener("click", function () { trials.page += 1; renderTrials(); });
    });
  }

  // Points of traces whose meta is a trials URL carry [trial id, seq, ...θ] as customdata: a
  // click opens the trial's page (on a served page: a self-contained file has no urls.page).
  function onClickOpenTrial(el) {
    if (el.__apeClick || !el.on) { return; }
    el.__apeClick = true;
    el.on("plotly_click", function (ev) {
      var served = state.data.urls && state.data.urls.page;
      var pt = ev && ev.points && ev.points[0];
      var base = pt && pt.data && pt.data.meta;
      if (!served || typeof base !== "string" || base.indexOf("/campaigns/") !== 0 ||
          !pt.customdata) { return; }
      window.location.href = base + "/" + pt.customdata[0];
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

  function hidden() { return document.visibilityState === "hidden"; }

  // At most one poll pending; none while the tab is hidden (visibilitychange resumes it).
  function schedule(delay) {
    var d = state.data;
    var flags = d.flags || {};
    if (state.polling || !(flags.live || flags.poll) || !d.urls || !d.urls.api) { return; }
    if (hidden()) { state.paused = true; return; }
    state.polling = true;
    setTimeout(poll, delay !== undefined ? delay : flags.live ? POLL_MS : IDLE_POLL_MS);
  }

  document.addEventListener("visibilitychange", function () {
    if (hidden() || !state.paused) { return; }
    state.paused = false;
    schedule(0);  // what it shows went stale while hidden
  });

  // The campaign list binds existing rows only: when campaigns appear or go, reload it.
  function rowsChanged(d) {
    return d.kind === "index" && state.data.display && d.display &&
      d.display.ids !== state.data.display.ids;
  }

  function poll() {
    // Hidden since this poll was scheduled: no request until the tab is shown again.
    if (hidden()) { state.polling = false; state.paused = true; return; }
    fetch(state.data.urls.api, { cache: "no-store", headers: authHeaders({ Accept: "application/json" }) })
      .then(function (r) { if (!r.ok) { throw new Error("HTTP " + r.status); } return r.json(); })
      .then(function (d) {
        // A reload would lose what is typed into the create form: then the list waits.
        if (rowsChanged(d) && !state.formTouched) { window.location.reload(); return; }
        state.data = d; state.polls += 1; return apply(d);
      })
      .catch(function () { state.errors += 1; })  // server restarting: try again next time
      .then(function () { state.polling = false; schedule(); });
  }

  // -- actions: every one is a REST call, with the API token of this browser session --------
  var TOKEN_KEY = "apetune.token";

  function token() {
    try { return window.sessionStorage.getItem(TOKEN_KEY) || ""; } catch (e) { return ""; }
  }

  function authHeaders(headers) {
    if (token()) { headers.Authorization = "Bearer " + token(); }
    return headers;
  }

  function post(url, body) {
    var headers = authHeaders({ "Content-Type": "application/json", Accept: "application/json" });
    return fetch(url, { method: "POST", headers: headers, body: JSON.stringify(body) })
      .then(function (r) {
        return r.text().then(function (text) {
          var parsed = null;
          try { parsed = JSON.parse(text); } catch (e) { parsed = { detail: text }; }
          return { ok: r.ok, status: r.status, body: parsed };
        });
      });
  }

  // One line for a refused request; a 401 also shows the token fields.
  function refusal(res) {
    if (res.status === 401) {
      each("[data-token-box]", function (el) { el.hidden = false; });
      return "refused (401): this server needs its API token; enter it and try again";
    }
    var detail = res.body && res.body.detail;
    if (Array.isArray(detail)) {
      detail = detail.map(function (e) { return e.msg || JSON.stringify(e); }).join("; ");
    } else if (typeof detail !== "string") { detail = JSON.stringify(detail); }
    return "refused (" + res.status + "): " + detail;
  }

  function validate(button) {
    var message = button.parentNode.querySelector("[data-validate-message]");
    button.disabled = true;
    post(button.getAttribute("data-validate"),
         { executions: parseInt(button.getAttribute("data-executions"), 10) })
      .then(function (res) {
        if (res.ok) {
          if (message) { message.textContent = "validation started"; }
          state.data.flags.live = true;
          schedule();
        } else {
          if (message) { message.textContent = refusal(res); }
          button.disabled = false;
        }
      }).catch(function (err) {
        if (message) { message.textContent = "failed: " + err; }
        button.disabled = false;
      });
  }

  function action(button) {
    var message = button.parentNode.querySelector("[data-action-message]");
    button.disabled = true;
    post(button.getAttribute("data-action"), {}).then(function (res) {
      if (res.ok) {
        if (message) { message.textContent = button.getAttribute("data-action-done") || "done"; }
        state.data.flags.live = true;  // poll once more: the page follows the new status
        schedule();
      } else {
        if (message) { message.textContent = refusal(res); }
        button.disabled = false;
      }
    }).catch(function (err) {
      if (message) { message.textContent = "failed: " + err; }
      button.disabled = false;
    });
  }

  // The create-campaign form: the body of POST /api/campaigns; errors next to their field.
  var INTEGER_FIELDS = ["budget", "executions_per_trial", "parallel_trials", "seed"];

  function formBody(form) {
    var body = {};
    Array.prototype.forEach.call(form.elements, function (el) {
      if (!el.name || el.type === "password") { return; }
      var v = el.value.trim();
      if (INTEGER_FIELDS.indexOf(el.name) >= 0) {
        // Digits become a number; anything else goes as typed, for the server to refuse.
        body[el.name] = /^-?\d+$/.test(v) ? parseInt(v, 10) : v;
      } else { body[el.name] = v; }
    });
    var system = form.querySelector("[data-system]");
    var opt = system && system.options[system.selectedIndex];
    if (opt && opt.getAttribute("data-label") === "model") {
      body.model = body.context; delete body.context;
    }
    return body;
  }

  function clearErrors(form) {
    Array.prototype.forEach.call(form.querySelectorAll(".field-error"), function (el) {
      el.parentNode.removeChild(el);
    });
    Array.prototype.forEach.call(form.querySelectorAll(".invalid"), function (el) {
      el.classList.remove("invalid");
    });
    var general = form.querySelector("[data-form-error]");
    general.hidden = true; general.textContent = "";
  }

  function showErrors(form, res) {
    var general = form.querySelector("[data-form-error]");
    var detail = res.body && res.body.detail;
    var rest = [];
    if (res.status === 422 && Array.isArray(detail)) {
      detail.forEach(function (e) {
        var loc = e.loc || [], name = loc[loc.length - 1];
        if (name === "model") { name = "context"; }
        var field = name && form.querySelector('[name="' + name + '"]');
        if (field) {
          field.classList.add("invalid");
          var note = document.createElement("span");
          note.className = "field-error";
          note.setAttribute("data-error-for", name);
          note.textContent = e.msg;
          field.parentNode.appendChild(note);
        } else { rest.push(e.msg || JSON.stringify(e)); }
      });
    } else { rest.push(refusal(res)); }
    if (rest.length) { general.textContent = rest.join("; "); general.hidden = false; }
  }

  function wireForm(form) {
    form.addEventListener("input", function () { state.formTouched = true; });
    var system = form.querySelector("[data-system]");
    var context = form.querySelector("[data-context]");
    var label = form.querySelector("[data-context-label]");
    system.addEventListener("change", function () {
      var opt = system.options[system.selectedIndex];
      var l = opt.getAttribute("data-label");
      label.textContent = l.charAt(0).toUpperCase() + l.slice(1);
      context.innerHTML = "";
      opt.getAttribute("data-contexts").split(",").forEach(function (c) {
        var o = document.createElement("option"); o.textContent = c; context.appendChild(o);
      });
    });
    form.addEventListener("submit", function (ev) {
      ev.preventDefault();
      clearErrors(form);
      var button = form.querySelector('[type="submit"]');
      button.disabled = true;
      post("/api/campaigns", formBody(form)).then(function (res) {
        if (res.ok && res.body && res.body.id) {
          window.location.href = "/campaigns/" + res.body.id;
          return;
        }
        showErrors(form, res);
        button.disabled = false;
      }).catch(function (err) {
        showErrors(form, { status: 0, body: { detail: String(err) } });
        button.disabled = false;
      });
    });
  }

  // Downloads with the token: a plain link cannot send a header, so fetch and save the file.
  function download(url, el) {
    var message = el.parentNode.querySelector("[data-download-message]");
    fetch(url, { cache: "no-store", headers: authHeaders({}) }).then(function (r) {
      if (!r.ok) {
        return r.text().then(function (text) {
          var parsed; try { parsed = JSON.parse(text); } catch (e) { parsed = { detail: text }; }
          throw new Error(refusal({ status: r.status, body: parsed }));
        });
      }
      var cd = r.headers.get("Content-Disposition") || "";
      var m = /filename="?([^";]+)"?/.exec(cd);
      return r.blob().then(function (blob) {
        var a = document.createElement("a");
        a.href = URL.createObjectURL(blob);
        a.download = m ? m[1] : (url.split("?")[0].split("/").pop() || "download");
        document.body.appendChild(a); a.click(); document.body.removeChild(a);
        setTimeout(function () { URL.revokeObjectURL(a.href); }, 10000);
        if (message) { message.textContent = ""; }
      });
    }).catch(function (err) {
      if (message) { message.textContent = String(err.message || err); }
    });
  }

  each("a[data-download]", function (el) {
    el.addEventListener("click", function (ev) {
      if (!token()) { return; }  // no token: the browser follows the link as ever
      ev.preventDefault();
      download(el.getAttribute("href"), el);
    });
  });
  each("form[data-download]", function (form) {
    form.addEventListener("submit", function (ev) {
      if (!token()) { return; }
      ev.preventDefault();
      var query = new URLSearchParams(new FormData(form)).toString();
      download(form.getAttribute("action") + "?" + query, form);
    });
  });
  if (state.data.auth && state.data.auth.token) {
    each("[data-token-box]", function (el) { el.hidden = false; });
  }

  each("[data-token]", function (el) {
    el.value = token();
    el.addEventListener("input", function () {
      try { window.sessionStorage.setItem(TOKEN_KEY, el.value.trim()); } catch (e) { /* private mode */ }
      each("[data-token]", function (other) { if (other !== el) { other.value = el.value; } });
    });
  });
  each("[data-action]", function (el) {
    el.addEventListener("click", function () { action(el); });
  });
  each("[data-create-campaign]", wireForm);

  each("[data-validate]", function (el) {
    el.addEventListener("click", function () { validate(el); });
  });
  wireTrials();
  // Figures in a closed <details> are drawn when it is first opened.
  // On a served page they are fetched then (urls.parameters: about 1 MB for 1,000 trials),
  // again at each opening; a self-contained file has them inline.
  each("details[data-lazy-figures]", function (el) {
    el.addEventListener("toggle", function () {
      if (!el.open) { return; }
      var url = state.data.urls && state.data.urls.parameters;
      var load = !url ? Promise.resolve() :
        fetch(url, { cache: "no-store", headers: authHeaders({ Accept: "application/json" }) })
          .then(function (r) { if (!r.ok) { throw new Error("HTTP " + r.status); } return r.json(); })
          .then(function (p) { state.lazyFigures = p.figures || {}; });
      load.then(function () { return apply(state.data); })
        .then(function () { state.lazyDrawn = true; })
        .catch(function () { state.errors += 1; });
    });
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
