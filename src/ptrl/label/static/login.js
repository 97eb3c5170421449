// The login link (/login?token=...) exchanges itself for the cookie: the token leaves the address bar
// and the history at once, and travels on in the body of a same-origin POST.
(function () {
  const form = document.getElementById("exchange");
  if (!form) return;
  history.replaceState(null, "", "/login");
  form.submit();
})();
