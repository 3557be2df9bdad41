/* The unlock page (service.http_guard): a page refused for want of the API token. With a token
 * in this tab's sessionStorage (typed here, or on an earlier page), fetch the page again with
 * Authorization: Bearer and put it in place of this one: its head and body, then its scripts,
 * re-created in order (scripts set through innerHTML do not run), so report.js starts on the
 * real page as after a normal load. A wrong token leaves the form with a message.
 */
(function () {
  "use strict";
  var KEY = "apetune.token";  // the key report.js reads
  var form = document.querySelector("[data-unlock]");
  var input = document.querySelector("[data-unlock-token]");
  var message = document.querySelector("[data-unlock-message]");

  function stored() {
    try { return window.sessionStorage.getItem(KEY) || ""; } catch (e) { return ""; }
  }

  function swap(html) {
    var doc = new DOMParser().parseFromString(html, "text/html");
    document.title = doc.title;
    document.head.innerHTML = doc.head.innerHTML;
    Array.prototype.forEach.call(doc.body.attributes, function (a) {
      document.body.setAttribute(a.name, a.value);
    });
    document.body.innerHTML = doc.body.innerHTML;
    var scripts = Array.prototype.slice.call(document.querySelectorAll("script[src]"));
    scripts.forEach(function (old) {
      var s = document.createElement("script");
      s.src = old.getAttribute("src");
      if (old.id) { s.id = old.id; }
      s.async = old.hasAttribute("async");  // report.js after plotly's tag, as on the page
      old.parentNode.replaceChild(s, old);
    });
  }

  function open(token) {
    message.textContent = "loading…";
    fetch(window.location.href, {
      cache: "no-store", headers: { Authorization: "Bearer " + token, Accept: "text/html" }
    }).then(function (r) {
      if (r.status === 401) {
        message.textContent = "refused (401): wrong token";
        try { window.sessionStorage.removeItem(KEY); } catch (e) { /* private mode */ }
        return;
      }
      return r.text().then(swap);
    }).catch(function (err) { message.textContent = "failed: " + err; });
  }

  form.addEventListener("submit", function (ev) {
    ev.preventDefault();
    var token = input.value.trim();
    if (!token) { message.textContent = "enter the token"; return; }
    try { window.sessionStorage.setItem(KEY, token); } catch (e) { /* private mode */ }
    open(token);
  });
  if (stored()) { open(stored()); }
})();
