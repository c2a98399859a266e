// Device-reader check: runs the bundle's own KsAprDatabase.cs over a .ksdb, as the phone would.
//   mono KsAprVerify.exe DATABASE.ksdb   → prints "ok" (exit 0) or "KIND: message" (exit 3)
using System;
using System.IO;
using KsApr;

static class KsAprVerify
{
    static int Main(string[] args)
    {
        try
        {
            var db = KsAprDatabase.Load(File.ReadAllBytes(args[0]));
            db.Verify();
            Console.WriteLine("ok");
            return 0;
        }
        catch (KsAprFormatException e)
        {
            Console.WriteLine(e.Kind + ": " + e.Message);
            return 3;
        }
    }
}
