-- KEYS: the six job keys. ARGV: id, owner ('' for any), now, expires_at, record_ttl_s.
-- Returns the status before, or false when the job is unknown or another owner's (nothing changes).
local id = ARGV[1]
local f = redis.call('HMGET', JOB, 'status', 'owner')
if not f[1] then return false end
if ARGV[2] ~= '' and (f[2] or ANONYMOUS) ~= ARGV[2] then return false end
if f[1] == 'queued' then
  finish(id, 'canceled', ARGV[3], ARGV[4], ARGV[5], 'canceled', 'canceled before it started')
elseif f[1] == 'running' then
  redis.call('HSET', JOB, 'cancel_requested', 1)
end
return f[1]
