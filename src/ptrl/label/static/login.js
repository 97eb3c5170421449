// A login link (/login?code=... or ?token=...) exchanges itself for a session cookie: the code leaves
// the address bar and the history at once, and travels on in the body of a same-origin POST.
(function () {
  const form = document.getElementById("exchange");
  if (!form) return;
  history.replaceState(null, "", "/login");
  form.submit();
})();
